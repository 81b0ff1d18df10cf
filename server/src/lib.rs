//! # bellows-server
//!
//! The library behind `bellowsd`: typed configuration, device supervision,
//! the estimation pipeline, the gRPC services and SQLite storage. The server
//! issue fills it.
