//! The Python client (clients/python) as its users get it: ruff and mypy
//! (strict) over the package, its tests and the examples, then its pytest
//! suite, which starts bellowsd processes of its own (the binaries built
//! beside this test) and drives them over gRPC on loopback.
//!
//! A test binary of its own, so that Python never shares the two cores with
//! the main suite's timing-sensitive tests.

use std::path::{Path, PathBuf};
use std::process::Command;

fn package() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../clients/python")
}

/// Runs `python -m MODULE ARGS` in clients/python; panics with its output if it fails.
fn module(python: &Path, module: &str, args: &[&str]) {
    let bellowsd = bellows_e2e::workspace_bin("bellowsd").expect("bellowsd is built beside the tests");
    let cli = bellows_e2e::workspace_bin("bellows").expect("the bellows binary is built beside the tests");
    let out = Command::new(python)
        .args(["-m", module])
        .args(args)
        .current_dir(package())
        .env("BELLOWSD", bellowsd)
        .env("BELLOWS_CLI", cli)
        .env_remove("BELLOWS_SERVER")
        .env_remove("BELLOWS_TOKEN")
        .env_remove("BELLOWS_TLS_CA")
        .output()
        .unwrap_or_else(|e| panic!("{python:?} -m {module}: {e}"));
    assert!(
        out.status.success(),
        "{module} {args:?} failed:\n{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    eprintln!("{module} {args:?}: {}", String::from_utf8_lossy(&out.stdout).lines().last().unwrap_or(""));
}

#[test]
fn the_python_client_is_lint_clean_strictly_typed_and_passes_its_suite_against_bellowsd() {
    let Some(python) = bellows_e2e::python_client() else { return };
    module(&python, "ruff", &["check", ".", "../../examples/python"]);
    module(&python, "ruff", &["format", "--check", ".", "../../examples/python"]);
    module(&python, "mypy", &[]);
    // Four workers: the suite waits on its servers' real time (captures,
    // restarts, rate limits), not on the CPU; each test has servers of its own.
    module(&python, "pytest", &["-q", "-p", "no:cacheprovider", "-n", "4"]);
}
