//! The server's error type, and the one place it becomes a gRPC status.

use thiserror::Error;
use tonic::{Code, Status};

/// What can go wrong in the server.
#[derive(Debug, Error)]
#[non_exhaustive]
pub enum ServerError {
    /// A joint name that is not configured.
    #[error("no joint named {:?}; this server has {}", crate::limits::clip(.0), .1)]
    UnknownJoint(String, String),
    /// A request field is out of range or malformed.
    #[error("{0}")]
    InvalidArgument(String),
    /// The joint has no estimate yet, or its device is not connected.
    #[error("{0}")]
    Unavailable(String),
    /// The configuration file or flags are wrong.
    #[error("invalid configuration: {0}")]
    Config(String),
    /// A device-layer failure.
    #[error(transparent)]
    Device(#[from] bellows_device::DeviceError),
    /// A model failure.
    #[error(transparent)]
    Model(#[from] bellows_model::ModelError),
    /// The run store.
    #[error(transparent)]
    Store(#[from] crate::store::StoreError),
    /// The request conflicts with the present state.
    #[error("{0}")]
    FailedPrecondition(String),
    /// A limit of the server's own is reached (a queue, a count in flight);
    /// the message names the limit's key.
    #[error("{0}")]
    Exhausted(String),
    /// I/O (binding, files).
    #[error("{context}: {source}")]
    Io {
        /// What was being done.
        context: String,
        /// Why it failed.
        #[source]
        source: std::io::Error,
    },
}

impl From<ServerError> for Status {
    fn from(e: ServerError) -> Status {
        use bellows_device::DeviceError as D;
        let code = match &e {
            ServerError::UnknownJoint(..) => Code::NotFound,
            ServerError::InvalidArgument(_) | ServerError::Config(_) => Code::InvalidArgument,
            ServerError::Unavailable(_) => Code::Unavailable,
            ServerError::Device(D::InvalidConfig(_) | D::InvalidArgument(_)) => Code::InvalidArgument,
            ServerError::Device(D::NotConnected(_) | D::Timeout(_) | D::Serial { .. }) => Code::Unavailable,
            // The device answered, but not as asked (a refusal, the wrong
            // chip, an old protocol): the joint's state, not the request's.
            ServerError::Device(_) => Code::FailedPrecondition,
            ServerError::Model(_) => Code::InvalidArgument,
            ServerError::Io { .. } => Code::Internal,
            ServerError::FailedPrecondition(_) => Code::FailedPrecondition,
            ServerError::Exhausted(_) => Code::ResourceExhausted,
            ServerError::Store(crate::store::StoreError::UnknownRun(_) | crate::store::StoreError::UnknownCalibration(..)) => {
                Code::NotFound
            }
            ServerError::Store(crate::store::StoreError::InvalidArgument(_)) => Code::InvalidArgument,
            ServerError::Store(crate::store::StoreError::Referenced { .. }) => Code::FailedPrecondition,
            // Storage faults are the server's, never the request's: a full
            // disk the client can wait out, anything else the store cannot
            // do now.
            ServerError::Store(e) if e.is_full() => Code::ResourceExhausted,
            ServerError::Store(crate::store::StoreError::Damaged(_)) => Code::Internal,
            ServerError::Store(_) => Code::Unavailable,
        };
        if code == Code::Internal {
            // Details stay in the log; the client learns only that it failed.
            tracing::error!(error = %e, "internal error");
            return Status::new(code, "internal error");
        }
        if let ServerError::Store(s) = &e
            && matches!(code, Code::Unavailable | Code::ResourceExhausted)
        {
            // The log has the whole cause; the client is told what to do.
            tracing::error!(error = %e, "the run store failed");
            let what = if code == Code::ResourceExhausted {
                "the server's disk or database is full; free space on it, then try again"
            } else {
                "the server's run store cannot do this now; try again, and see the server's log"
            };
            let detail = match s {
                crate::store::StoreError::Write { detail, .. } => crate::limits::clip(detail).to_string(),
                other => crate::limits::clip(&other.to_string()).to_string(),
            };
            return Status::new(code, format!("{what} ({detail})"));
        }
        Status::new(code, e.to_string())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::store::StoreError;

    fn code(e: ServerError) -> Code {
        Status::from(e).code()
    }

    /// Every class of server fault reaches the client as one: storage as
    /// RESOURCE_EXHAUSTED (full) or UNAVAILABLE, damaged data as INTERNAL,
    /// and only the request's own faults as INVALID_ARGUMENT or NOT_FOUND.
    /// (StopRun on a full disk answered INVALID_ARGUMENT.)
    #[tokio::test]
    async fn storage_faults_are_the_servers_and_client_faults_the_clients() {
        // A real SQLITE_FULL from a real database at its page limit.
        let pool = sqlx::sqlite::SqlitePoolOptions::new().max_connections(1).connect("sqlite::memory:").await.expect("a database");
        sqlx::query("CREATE TABLE t (b BLOB)").execute(&pool).await.expect("a table");
        sqlx::query("PRAGMA max_page_count = 2").execute(&pool).await.expect("a limit");
        let full = sqlx::query("INSERT INTO t VALUES (zeroblob(100000))").execute(&pool).await.expect_err("the database is full");
        let full = StoreError::Sql(full);
        assert!(full.is_full(), "{full}");
        let st = Status::from(ServerError::Store(full));
        assert_eq!(st.code(), Code::ResourceExhausted);
        assert!(st.message().contains("full"), "{}", st.message());
        // What the writer's flush answers on a full disk (the StopRun path), and on any other failure.
        let flush_full = StoreError::Write { full: true, detail: "database or disk is full".into() };
        assert_eq!(code(ServerError::Store(flush_full)), Code::ResourceExhausted);
        let enospc = StoreError::Sql(sqlx::Error::Io(std::io::Error::from_raw_os_error(28)));
        assert_eq!(code(ServerError::Store(enospc)), Code::ResourceExhausted);
        assert_eq!(code(ServerError::Store(StoreError::Write { full: false, detail: "the writer has stopped".into() })), Code::Unavailable);
        assert_eq!(code(ServerError::Store(StoreError::Sql(sqlx::Error::PoolTimedOut))), Code::Unavailable);
        assert_eq!(code(ServerError::Store(StoreError::Sql(sqlx::Error::PoolClosed))), Code::Unavailable);
        let io = StoreError::LockFile { lock: "x".into(), source: std::io::Error::other("EIO") };
        assert_eq!(code(ServerError::Store(io)), Code::Unavailable);
        assert_eq!(code(ServerError::Store(StoreError::Damaged("stored version 9999999999".into()))), Code::Internal);
        // The request's own faults stay the client's.
        assert_eq!(code(ServerError::Store(StoreError::UnknownRun(5))), Code::NotFound);
        assert_eq!(code(ServerError::Store(StoreError::InvalidArgument("time range is reversed".into()))), Code::InvalidArgument);
        assert_eq!(code(ServerError::InvalidArgument("x".into())), Code::InvalidArgument);
        assert_eq!(code(ServerError::Exhausted("heavy_queue_max".into())), Code::ResourceExhausted);
        assert_eq!(code(ServerError::Io { context: "x".into(), source: std::io::Error::other("y") }), Code::Internal);
    }
}
