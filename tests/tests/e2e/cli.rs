//! The `bellows` CLI against a live server: calibrations, control and runs,
//! as a user types them, with their exit codes and JSON.

use super::*;
use std::process::Command;

fn bellows(url: &str, args: &[&str]) -> std::process::Output {
    let bin = bellows_e2e::workspace_bin("bellows").expect("the bellows binary is built beside the tests");
    Command::new(bin).arg("--server").arg(url).args(args).output().expect("runs")
}

fn ok_json(url: &str, args: &[&str]) -> serde_json::Value {
    let out = bellows(url, args);
    assert!(out.status.success(), "{args:?}: {}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout)
        .unwrap_or_else(|e| panic!("{args:?} printed no JSON ({e}): {}", String::from_utf8_lossy(&out.stdout)))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn calib_control_and_runs_commands_work_against_a_server() {
    let (server, _c) = serving(Config::default_mock()).await;
    let url = server.url();
    let dir = temp_dir("cli");
    // A document to upload: the model's own calibration.
    let g = bellows_model::geometry::JointGeometry::default();
    let (cal, _) = bellows_model::estimator::JointCalibration::from_model(&g).expect("model");
    let doc = bellows_model::document::CalibrationDocument::new(&cal, &g, [104e-12; 4], Default::default(), Default::default());
    let file = dir.join("cal.json");
    std::fs::write(&file, serde_json::to_string_pretty(&doc).expect("json")).expect("write");
    let f = file.to_str().expect("utf-8 path");
    let out = bellows(&url, &["calib", "upload", f, "--activate"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let list = ok_json(&url, &["calib", "list", "--json"]);
    assert_eq!(list["active_version"], 1);
    assert_eq!(list["calibrations"][0]["version"], 1);
    let exported = dir.join("out.json");
    assert!(bellows(&url, &["calib", "export", "1", "--out", exported.to_str().expect("path")]).status.success());
    assert!(std::fs::read_to_string(&exported).expect("written").contains("bellows.calibration/1"));
    // A broken document: exit 2, and the field named.
    std::fs::write(&file, "{\"format\": \"bellows.calibration/1\"}").expect("write");
    let bad = bellows(&url, &["calib", "upload", f]);
    assert_eq!(bad.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&bad.stderr).contains("missing field"), "{}", String::from_utf8_lossy(&bad.stderr));
    // Control: the configuration, a short hold, and the run it recorded.
    let cfg = ok_json(&url, &["control", "config", "--json"]);
    assert_eq!(cfg["loop_period_ms"], 15.0);
    assert_eq!(cfg["safe_state"], "base");
    let hold = bellows(&url, &["control", "hold", "--v-deg", "10", "--seconds", "1"]);
    assert!(hold.status.success(), "{}", String::from_utf8_lossy(&hold.stderr));
    assert!(String::from_utf8_lossy(&hold.stdout).contains("SESSION_END_REASON_FINISHED"));
    let runs = ok_json(&url, &["runs", "list", "--json"]);
    let run = runs.as_array().expect("array").iter().find(|r| r["label"] == "bellows control hold").expect("the session's run").clone();
    let id = run["run_id"].as_i64().expect("id").to_string();
    assert!(run.get("controlled_samples").is_none(), "not computed yet, so left out rather than 0: {run}");
    let shown = ok_json(&url, &["runs", "show", &id, "--json"]);
    assert!(shown["controlled_samples"].as_i64().expect("count") > 0, "{shown}");
    // `show` computed the summaries and the server kept them: the listing now has them.
    let runs = ok_json(&url, &["runs", "list", "--json"]);
    let run = runs.as_array().expect("array").iter().find(|r| r["run_id"] == run["run_id"]).expect("listed").clone();
    assert_eq!(run["controlled_samples"], shown["controlled_samples"], "{run}");
    assert_eq!(run["rms_tracking_error_deg"], shown["rms_tracking_error_deg"], "{run}");
    let table = bellows(&url, &["runs", "list"]);
    assert!(String::from_utf8_lossy(&table.stdout).contains("tracking"), "{}", String::from_utf8_lossy(&table.stdout));
    let re = ok_json(&url, &["runs", "reestimate", &id, "--calibration", "0", "--json"]);
    assert!(re["samples"].as_i64().expect("samples") > 0 && re["rms_difference_deg"].as_f64().is_some(), "{re}");
    let png = dir.join("run.png");
    assert!(bellows(&url, &["runs", "plot", &id, "--out", png.to_str().expect("path")]).status.success());
    assert!(std::fs::metadata(&png).expect("plotted").len() > 10_000);
    // Unknown joint: exit 6.
    assert_eq!(bellows(&url, &["control", "config", "--joint", "elbow"]).status.code(), Some(6));
    server.stop().await.expect("clean stop");
}
