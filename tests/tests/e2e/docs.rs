//! The docs describe the software, not its history: no issue references,
//! commit hashes or dates in docs/ or the README. Example outputs use one
//! placeholder date, 2000-01-01.

use std::path::{Path, PathBuf};

fn doc_files() -> Vec<PathBuf> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let mut files = vec![root.join("README.md")];
    let mut dirs = vec![root.join("docs")];
    while let Some(d) = dirs.pop() {
        for e in std::fs::read_dir(&d).expect("docs/ is readable").flatten() {
            let p = e.path();
            if p.is_dir() {
                dirs.push(p);
            } else if p.extension().is_some_and(|x| x == "md") {
                files.push(p);
            }
        }
    }
    files
}

/// What in `text` reads as history: "the issue", a hex word of 7–40
/// characters with a letter and a digit (a commit hash), a YYYY-MM-DD date
/// other than the placeholder.
fn history(text: &str) -> Vec<String> {
    let mut found = Vec::new();
    let lower = text.to_lowercase();
    if let Some(at) = lower.find("the issue") {
        found.push(format!("\"the issue\" at byte {at}"));
    }
    let words = text.split(|c: char| !c.is_ascii_alphanumeric() && c != '-');
    for w in words {
        for part in w.split('-') {
            let hex = part.chars().all(|c| c.is_ascii_hexdigit());
            let letter = part.chars().any(|c| c.is_ascii_alphabetic());
            let digit = part.chars().any(|c| c.is_ascii_digit());
            if hex && letter && digit && (7..=40).contains(&part.len()) {
                found.push(format!("hex word {part:?}"));
            }
        }
        let b = w.as_bytes();
        for i in 0..b.len().saturating_sub(9) {
            let d = &b[i..i + 10];
            let digits = |r: std::ops::Range<usize>| d[r].iter().all(u8::is_ascii_digit);
            let bounded = (i == 0 || !b[i - 1].is_ascii_digit()) && (i + 10 == b.len() || !b[i + 10].is_ascii_digit());
            if bounded && digits(0..4) && d[4] == b'-' && digits(5..7) && d[7] == b'-' && digits(8..10) && d != b"2000-01-01" {
                found.push(format!("date {}", String::from_utf8_lossy(d)));
            }
        }
    }
    found
}

#[test]
fn the_checker_finds_history_and_lets_the_placeholder_pass() {
    assert_eq!(history("as the Issue asked").len(), 1);
    assert_eq!(history("built from d3c7a7d, on 2026-12-22").len(), 2);
    assert!(history("on 2000-01-01, register 0x7E, 1e-5 H, ldc1614, sha256 deadbeef, 1234567").is_empty());
}

#[test]
fn the_docs_hold_no_issue_references_hashes_or_dates() {
    let mut bad = Vec::new();
    for f in doc_files() {
        let text = std::fs::read_to_string(&f).expect("a doc is readable");
        for (n, line) in text.lines().enumerate() {
            for h in history(line) {
                bad.push(format!("{}:{}: {h}", f.display(), n + 1));
            }
        }
    }
    assert!(bad.is_empty(), "docs describe the software, not its history:\n{}", bad.join("\n"));
}
