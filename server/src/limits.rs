//! Bounds on what clients may send as free text, and on what of it the
//! server repeats. Two 2 MB run labels once made every ListRuns 20 MB, and
//! an unbounded string echoed into an error or a log line is the same
//! attack on every reader of those.

use crate::error::ServerError;

/// Longest run label, characters.
pub const LABEL_MAX_CHARS: usize = 256;

/// Longest run or calibration notes, bytes (16 KiB).
pub const NOTES_MAX_BYTES: usize = 16 * 1024;

/// Longest joint name, characters.
pub const JOINT_NAME_MAX_CHARS: usize = 64;

/// Longest piece of a client's string repeated in an error or a log line, characters.
pub const ECHO_MAX_CHARS: usize = 64;

/// `s` cut to [`ECHO_MAX_CHARS`], with "…" and the full length when cut: safe to repeat.
pub fn clip(s: &str) -> String {
    match s.char_indices().nth(ECHO_MAX_CHARS) {
        None => s.to_string(),
        Some((at, _)) => format!("{}… ({} bytes)", &s[..at], s.len()),
    }
}

/// Refuses a `what` longer than `max_chars` characters.
pub fn chars(what: &str, s: &str, max_chars: usize) -> Result<(), ServerError> {
    let n = s.chars().count();
    if n > max_chars {
        return Err(ServerError::InvalidArgument(format!("{what} is {n} characters long; the limit is {max_chars}")));
    }
    Ok(())
}

/// Refuses a `what` longer than `max_bytes` bytes.
pub fn bytes(what: &str, s: &str, max_bytes: usize) -> Result<(), ServerError> {
    if s.len() > max_bytes {
        return Err(ServerError::InvalidArgument(format!("{what} is {} bytes long; the limit is {max_bytes}", s.len())));
    }
    Ok(())
}

/// Run ids a calibration's provenance may name (source and holdout runs
/// each): a paper's capture names one or a few, and an unbounded list once
/// exempted every future run from retention.
pub const PROVENANCE_RUNS_MAX: usize = 10_000;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn clip_keeps_short_strings_and_cuts_long_ones_on_a_character_boundary() {
        assert_eq!(clip("joint0"), "joint0");
        let long = "é".repeat(1000);
        let c = clip(&long);
        assert!(c.starts_with(&"é".repeat(ECHO_MAX_CHARS)) && c.ends_with("(2000 bytes)"), "{c}");
        assert!(c.chars().count() < ECHO_MAX_CHARS + 20);
    }

    #[test]
    fn bounds_count_characters_and_bytes_as_named() {
        assert!(chars("label", &"é".repeat(LABEL_MAX_CHARS), LABEL_MAX_CHARS).is_ok());
        let e = chars("label", &"x".repeat(LABEL_MAX_CHARS + 1), LABEL_MAX_CHARS).unwrap_err().to_string();
        assert!(e.contains("257 characters") && e.contains("256"), "{e}");
        assert!(bytes("notes", &"x".repeat(NOTES_MAX_BYTES + 1), NOTES_MAX_BYTES).is_err());
    }
}
