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
            ServerError::Device(_) => Code::FailedPrecondition,
            ServerError::Model(_) => Code::InvalidArgument,
            ServerError::Io { .. } => Code::Internal,
            ServerError::FailedPrecondition(_) => Code::FailedPrecondition,
            ServerError::Exhausted(_) => Code::ResourceExhausted,
            ServerError::Store(crate::store::StoreError::UnknownRun(_) | crate::store::StoreError::UnknownCalibration(..)) => {
                Code::NotFound
            }
            ServerError::Store(crate::store::StoreError::InvalidArgument(_)) => Code::InvalidArgument,
            ServerError::Store(crate::store::StoreError::NewerSchema { .. } | crate::store::StoreError::Referenced { .. }) => {
                Code::FailedPrecondition
            }
            ServerError::Store(_) => Code::Internal,
        };
        if code == Code::Internal {
            // Details stay in the log; the client learns only that it failed.
            tracing::error!(error = %e, "internal error");
            return Status::new(code, "internal error");
        }
        Status::new(code, e.to_string())
    }
}
