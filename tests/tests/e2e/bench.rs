//! `bellows-bench`, the source of docs/performance.md's figures, run
//! briefly through the binary: each subcommand prints the JSON fields the
//! docs and other tools read, with values it measured.

use std::process::Command;

fn bench_json(args: &[&str]) -> serde_json::Value {
    let out = Command::new(env!("CARGO_BIN_EXE_bellows-bench")).args(args).arg("--json").output().expect("runs");
    assert!(out.status.success(), "{args:?}: {}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout)
        .unwrap_or_else(|e| panic!("{args:?} printed no JSON ({e}): {}", String::from_utf8_lossy(&out.stdout)))
}

fn positive(j: &serde_json::Value, field: &str) -> f64 {
    let v = j[field].as_f64().unwrap_or_else(|| panic!("{field} missing: {j}"));
    assert!(v.is_finite() && v > 0.0, "{field} = {v}: {j}");
    v
}

#[test]
fn stream_reports_its_latency_fields_with_the_baseline_beside_them() {
    // Two subscribers for a second, on CPU 0 like a pinned run, over TLS:
    // the options docs/performance.md's table uses all work together.
    let j = bench_json(&["stream", "--subscribers", "2", "--seconds", "1", "--tls", "--cpus", "0"]);
    assert_eq!(j["subscribers"], 2);
    assert_eq!(j["tls"], true);
    assert_eq!(j["cpus"], serde_json::json!([0]));
    for f in ["p50_us", "p99_us", "p999_us", "server_cpu_percent", "baseline_p50_us", "baseline_p99_us", "baseline_p999_us"] {
        positive(&j, f);
    }
    assert!(positive(&j, "p50_us") <= positive(&j, "p99_us") && positive(&j, "p99_us") <= positive(&j, "p999_us"), "{j}");
    // About two subscribers × 1 000 poses. (Drops are counted, not ruled
    // out: a debug build under the rest of the suite may lose a sample.)
    assert!(j["latency_samples"].as_u64().is_some_and(|n| n > 1000), "{j}");
    assert!(j["dropped"].as_u64().is_some(), "{j}");
    let rate = positive(&j, "rate_hz");
    assert!((500.0..1500.0).contains(&rate), "{rate} Hz");
}

#[test]
fn stall_and_pty_measure_the_floor() {
    let s = bench_json(&["stall", "--threads", "1", "--seconds", "0.3"]);
    assert_eq!(s["threads"], 1);
    assert!(s["gaps_over_1ms"].as_u64().is_some() && s["max_gap_us"].as_f64().is_some_and(f64::is_finite), "{s}");
    let p = bench_json(&["pty", "--seconds", "0.5"]);
    assert_eq!(p["writes"], 500);
    assert!(positive(&p, "p50_us") <= positive(&p, "max_us"), "{p}");
}

#[test]
fn control_and_calib_report_their_timing() {
    let c = bench_json(&["control", "--seconds", "1", "--subscribers", "2"]);
    assert!(c["ticks"].as_u64().is_some_and(|n| n > 30), "about 66 ticks of 15 ms: {c}");
    for f in ["jitter_p50_us", "sample_to_command_p99_us"] {
        positive(&c, f);
    }
    let k = bench_json(&["calib", "--samples", "5000", "--activations", "2"]);
    assert_eq!((k["fit_samples"].as_u64(), k["activations"].as_u64()), (Some(5000), Some(2)), "{k}");
    positive(&k, "fit_200k_ms");
    positive(&k, "activation_max_ms");
}

#[test]
fn viewer_reports_bellowsds_cpu_with_and_without_a_viewer() {
    // Half-second windows at a 30 Hz scene: the fields, not the figures.
    let j = bench_json(&["viewer", "--seconds", "0.5", "--rounds", "1", "--scene-hz", "30"]);
    assert_eq!((j["rounds"].as_u64(), j["scene_hz"].as_f64()), (Some(1), Some(30.0)), "{j}");
    for f in ["cpu_without_viewer_pct", "cpu_with_viewer_pct", "cpu_ratio", "cpu_ratio_min", "cpu_ratio_max"] {
        positive(&j, f);
    }
    // Pose and raw at the sample rate (about 470 Hz each), scene and tf at 30 Hz.
    let rate = positive(&j, "viewer_messages_per_s");
    assert!((600.0..2000.0).contains(&rate), "{rate} messages a second: {j}");
    assert!(j["us_per_message"].as_f64().is_some_and(f64::is_finite), "{j}");
    // Only the transforms: one small message a scene period.
    let j = bench_json(&["viewer", "--seconds", "0.5", "--rounds", "1", "--scene-hz", "30", "--topics", "tf"]);
    assert_eq!(j["topics"], serde_json::json!(["tf"]), "{j}");
    let rate = positive(&j, "viewer_messages_per_s");
    assert!((20.0..40.0).contains(&rate), "{rate} transforms a second at 30 Hz: {j}");
    let out = Command::new(env!("CARGO_BIN_EXE_bellows-bench")).args(["viewer", "--topics", "tf,poses"]).output().expect("runs");
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("no channel \"poses\""), "{}", String::from_utf8_lossy(&out.stderr));
}

#[test]
fn bad_arguments_are_refused_with_a_message() {
    let out = Command::new(env!("CARGO_BIN_EXE_bellows-bench")).args(["stream", "--cpus", "4096"]).output().expect("runs");
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("CPU 4096"), "{}", String::from_utf8_lossy(&out.stderr));
    let out = Command::new(env!("CARGO_BIN_EXE_bellows-bench")).args(["stall", "--seconds", "0"]).output().expect("runs");
    assert!(!out.status.success());
}

#[test]
fn export_reports_each_format_beside_read_run_alone() {
    let j = bench_json(&["export", "--samples", "20000"]);
    assert!(j["samples"].as_u64().is_some_and(|n| n >= 19_000), "{j}");
    for f in [
        "read_only_samples_per_s",
        "csv_samples_per_s",
        "parquet_samples_per_s",
        "jsonl_samples_per_s",
        "csv_bytes_per_sample",
        "parquet_bytes_per_sample",
    ] {
        positive(&j, f);
    }
}
