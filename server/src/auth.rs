//! Bearer tokens with roles, checked in one tower layer in front of every
//! service (a tonic interceptor cannot see which method is called).
//!
//! Roles nest: admin ⊇ operator ⊇ viewer. Each method needs a role
//! ([`required_role`]); health checks and reflection are open, so that load
//! balancers and generic tools work. With no tokens configured (allowed only
//! on a loopback listener) every caller is an admin named `anonymous`.

use std::sync::Arc;
use std::task::{Context, Poll};

use serde::Deserialize;
use tonic::Status;
use tonic::body::Body;
use tonic::codegen::http;

/// What a token may do.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Deserialize, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Role {
    /// Read: joints, poses, streams, runs, calibrations.
    Viewer,
    /// Control: setpoints, pressures, runs, device reconnects.
    Operator,
    /// Calibrations, configuration, deleting runs.
    Admin,
}

/// A configured token.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TokenEntry {
    /// Who holds it (recorded as the author of runs and calibrations).
    pub name: String,
    /// The secret.
    pub token: String,
    /// Its role.
    pub role: Role,
}

/// The caller of a request, put into the request's extensions.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Caller {
    /// Token name, or `anonymous`.
    pub name: String,
    /// Role.
    pub role: Role,
}

/// The role a method needs; `None` for open methods (health, reflection).
pub fn required_role(path: &str) -> Option<Role> {
    if path.starts_with("/grpc.health.v1.Health/") || path.starts_with("/grpc.reflection.") {
        return None;
    }
    Some(match path {
        "/bellows.v1.JointService/ListJoints"
        | "/bellows.v1.JointService/GetJoint"
        | "/bellows.v1.JointService/GetPose"
        | "/bellows.v1.JointService/StreamPose"
        | "/bellows.v1.JointService/StreamRaw"
        | "/bellows.v1.JointService/GetDeviceConfig"
        | "/bellows.v1.RunService/ListRuns"
        | "/bellows.v1.RunService/GetRun"
        | "/bellows.v1.RunService/ReadRun"
        | "/bellows.v1.RunService/ExportRun"
        | "/bellows.v1.RunService/ReEstimate"
        | "/bellows.v1.ControlService/GetControllerConfig"
        | "/bellows.v1.CalibrationService/ListCalibrations"
        | "/bellows.v1.CalibrationService/GetCalibration"
        | "/bellows.v1.CalibrationService/ExportCalibration" => Role::Viewer,
        "/bellows.v1.JointService/ReconnectDevice"
        | "/bellows.v1.RunService/StartRun"
        | "/bellows.v1.RunService/StopRun"
        | "/bellows.v1.ControlService/Control"
        | "/bellows.v1.ControlService/SetPressures"
        | "/bellows.v1.ControlService/Stop" => Role::Operator,
        "/bellows.v1.JointService/SetDeviceConfig"
        | "/bellows.v1.JointService/CalibrateDrive"
        | "/bellows.v1.JointService/ReadRegister"
        | "/bellows.v1.JointService/WriteRegister"
        | "/bellows.v1.JointService/GetDac"
        | "/bellows.v1.JointService/PersistDacSafe"
        | "/bellows.v1.JointService/SelfTest"
        | "/bellows.v1.RunService/DeleteRun"
        | "/bellows.v1.ControlService/SetControllerConfig" => Role::Admin,
        // A method this table does not know needs the highest role: fail safe.
        _ => Role::Admin,
    })
}

/// Equality that takes as long for any two strings of a length.
fn same(a: &str, b: &str) -> bool {
    a.len() == b.len() && a.bytes().zip(b.bytes()).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// The token table.
#[derive(Debug, Clone, Default)]
pub struct Auth {
    tokens: Vec<TokenEntry>,
}

impl Auth {
    /// Tokens from the configuration; an empty list means everyone is `anonymous` admin.
    pub fn new(tokens: Vec<TokenEntry>) -> Self {
        Auth { tokens }
    }

    /// Whether any token is configured.
    pub fn enabled(&self) -> bool {
        !self.tokens.is_empty()
    }

    /// Who is calling `path` with these headers, or why not.
    pub fn check(&self, path: &str, headers: &http::HeaderMap) -> Result<Option<Caller>, Status> {
        let Some(needed) = required_role(path) else { return Ok(None) };
        if !self.enabled() {
            return Ok(Some(Caller { name: "anonymous".into(), role: Role::Admin }));
        }
        let value =
            headers.get(http::header::AUTHORIZATION).ok_or_else(|| Status::unauthenticated("missing authorization: Bearer <token>"))?;
        let value = value.to_str().map_err(|_| Status::unauthenticated("authorization header is not text"))?;
        let token = value.strip_prefix("Bearer ").ok_or_else(|| Status::unauthenticated("authorization must be \"Bearer <token>\""))?;
        let entry = self.tokens.iter().find(|t| same(&t.token, token)).ok_or_else(|| Status::unauthenticated("unknown token"))?;
        if entry.role < needed {
            return Err(Status::permission_denied(format!("{} has role {:?}; this call needs {:?}", entry.name, entry.role, needed)));
        }
        Ok(Some(Caller { name: entry.name.clone(), role: entry.role }))
    }
}

/// The tower layer.
#[derive(Debug, Clone)]
pub struct AuthLayer {
    auth: Arc<Auth>,
}

impl AuthLayer {
    /// A layer checking against `auth`.
    pub fn new(auth: Auth) -> Self {
        AuthLayer { auth: Arc::new(auth) }
    }
}

impl<S> tower_layer::Layer<S> for AuthLayer {
    type Service = AuthService<S>;

    fn layer(&self, inner: S) -> Self::Service {
        AuthService { inner, auth: Arc::clone(&self.auth) }
    }
}

/// The service the layer wraps around the router.
#[derive(Debug, Clone)]
pub struct AuthService<S> {
    inner: S,
    auth: Arc<Auth>,
}

type BoxFuture<T> = std::pin::Pin<Box<dyn std::future::Future<Output = T> + Send>>;

impl<S, B> tower_service::Service<http::Request<B>> for AuthService<S>
where
    S: tower_service::Service<http::Request<B>, Response = http::Response<Body>> + Clone + Send + 'static,
    S::Future: Send + 'static,
    B: Send + 'static,
{
    type Response = http::Response<Body>;
    type Error = S::Error;
    type Future = BoxFuture<Result<Self::Response, Self::Error>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, mut req: http::Request<B>) -> Self::Future {
        match self.auth.check(req.uri().path(), req.headers()) {
            Ok(caller) => {
                if let Some(c) = caller {
                    req.extensions_mut().insert(c);
                }
                // The clone that was made ready is the one to call (tower's contract).
                let clone = self.inner.clone();
                let mut inner = std::mem::replace(&mut self.inner, clone);
                Box::pin(inner.call(req))
            }
            Err(status) => {
                tracing::debug!(path = %req.uri().path(), code = ?status.code(), "request refused");
                Box::pin(async move { Ok(status.into_http()) })
            }
        }
    }
}

/// The name of whoever made a request (the token's name; `anonymous` without tokens).
pub fn caller_name<T>(r: &tonic::Request<T>) -> String {
    r.extensions().get::<Caller>().map(|c| c.name.clone()).unwrap_or_else(|| "anonymous".into())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn headers(token: &str) -> http::HeaderMap {
        let mut h = http::HeaderMap::new();
        h.insert(http::header::AUTHORIZATION, format!("Bearer {token}").parse().expect("ascii"));
        h
    }

    #[test]
    fn roles_nest_and_unknown_methods_need_admin() {
        let auth = Auth::new(vec![
            TokenEntry { name: "vera".into(), token: "v-secret".into(), role: Role::Viewer },
            TokenEntry { name: "otto".into(), token: "o-secret".into(), role: Role::Operator },
            TokenEntry { name: "ada".into(), token: "a-secret".into(), role: Role::Admin },
        ]);
        let get = "/bellows.v1.JointService/GetPose";
        let set = "/bellows.v1.JointService/SetDeviceConfig";
        assert_eq!(auth.check(get, &headers("v-secret")).expect("viewer reads").map(|c| c.name), Some("vera".into()));
        assert_eq!(auth.check(set, &headers("o-secret")).expect_err("operator may not configure").code(), tonic::Code::PermissionDenied);
        assert!(auth.check(set, &headers("a-secret")).is_ok());
        assert!(auth.check(get, &headers("a-secret")).is_ok(), "admin ⊇ viewer");
        assert_eq!(auth.check(get, &headers("nope")).expect_err("unknown").code(), tonic::Code::Unauthenticated);
        assert_eq!(auth.check(get, &http::HeaderMap::new()).expect_err("missing").code(), tonic::Code::Unauthenticated);
        assert_eq!(
            auth.check("/bellows.v1.FutureService/Do", &headers("o-secret")).expect_err("fail safe").code(),
            tonic::Code::PermissionDenied
        );
        assert_eq!(auth.check("/grpc.health.v1.Health/Check", &http::HeaderMap::new()).expect("open"), None);
    }

    #[test]
    fn no_tokens_means_anonymous_admin() {
        let c = Auth::default().check("/bellows.v1.JointService/SetDeviceConfig", &http::HeaderMap::new()).expect("open");
        assert_eq!(c, Some(Caller { name: "anonymous".into(), role: Role::Admin }));
    }
}
