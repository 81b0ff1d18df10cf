//! Times of the bellows.v1 messages the live view's data comes in. (A
//! snapshot is made by the server from its judged sample, live and exported
//! alike.)

/// Nanoseconds since 1970 of a protobuf timestamp (0 before 1970 or without one).
pub fn time_ns(t: Option<&prost_types::Timestamp>) -> u64 {
    t.map_or(0, |t| {
        let ns = i128::from(t.seconds) * 1_000_000_000 + i128::from(t.nanos);
        u64::try_from(ns).unwrap_or(0)
    })
}
