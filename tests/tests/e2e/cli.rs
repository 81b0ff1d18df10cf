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
    let dir = scratch_dir("cli");
    // A document to upload: the model's own calibration.
    let g = bellows_model::geometry::JointGeometry::default();
    let (cal, _) = bellows_model::estimator::JointCalibration::from_model(&g).expect("model");
    let doc = bellows_model::document::CalibrationDocument::new(&cal, &g, [104e-12; 4], Default::default(), Default::default());
    let file = dir.join("cal.json");
    std::fs::write(&file, serde_json::to_string_pretty(&doc).expect("json")).expect("write");
    let f = file.to_str().expect("utf-8 path");
    let out = bellows(&url, &["calib", "upload", f, "--activate", "--force"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let list = ok_json(&url, &["calib", "list", "--json"]);
    assert_eq!(list["active_version"], 1);
    // An uploaded document's holdout figure is its own claim: calib show says so.
    let shown = bellows(&url, &["calib", "show", "1"]);
    assert!(String::from_utf8_lossy(&shown.stdout).contains("unverified"), "{}", String::from_utf8_lossy(&shown.stdout));
    assert_eq!(ok_json(&url, &["calib", "show", "1", "--json"])["info"]["verified"], false);
    // The joint's counters include the bridge watchdog's trips, in JSON and in words.
    assert_eq!(ok_json(&url, &["joint", "joint0", "--json"])["watchdog_trips"], 0);
    let words = bellows(&url, &["joint", "joint0"]);
    assert!(String::from_utf8_lossy(&words.stdout).contains("watchdog trips   0"), "{}", String::from_utf8_lossy(&words.stdout));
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

/// The drive current as a bring-up step, as a user runs it: none stored at
/// first (the model's codes), refused under a control lease, made by the
/// chip's amplitude control on a vented joint, overridden by hand, and kept
/// in the database for the next server.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn drive_current_is_calibrated_on_request_stored_and_applied_by_the_next_server() {
    let db = scratch_dir("drive").join("bellows.db");
    let server = bellows_e2e::spawn_server_on(Config::default_mock(), db.clone()).await;
    let mut c = client(&server.url()).await;
    first_pose(&mut c, "joint0").await;
    let url = server.url();
    let cfg = ok_json(&url, &["device", "config", "--json"]);
    assert_eq!(cfg["drive_calibration"], serde_json::Value::Null, "{cfg}");
    assert_eq!(cfg["i2c_address"], 0x2A);
    // The model's coils: RP = L/(R·C) ≈ 60 kΩ, for which code 1 gives 1.4 V.
    let expected = bellows_server::drive::expected(&JointConfig::new("joint0", DeviceSource::Mock { payload_kg: 0.0 })).expect("model");
    let model_codes: Vec<u64> = expected.iter().map(|(code, _)| u64::from(*code)).collect();
    let shown: Vec<u64> = cfg["channels"].as_array().expect("channels").iter().map(|ch| ch["idrive"].as_u64().expect("idrive")).collect();
    assert_eq!(shown, model_codes);
    // Refused while a control session holds the joint.
    let s = c.open_control("joint0", pb::FeedbackSource::Inductance, None, "hold").await.expect("opens");
    let refused = bellows(&url, &["device", "calibrate-drive", "--json"]);
    assert!(!refused.status.success());
    assert!(String::from_utf8_lossy(&refused.stderr).contains("controlled by"), "{}", String::from_utf8_lossy(&refused.stderr));
    drop(s);
    // Once the lease is free (the dropped session ends), it runs.
    eventually(10, || {
        let mut c = c.clone();
        async move { c.get_joint("joint0").await.ok().filter(|j| j.control_holder.is_empty()) }
    })
    .await;
    let made = ok_json(&url, &["device", "calibrate-drive", "--json", "--timeout", "20"]);
    let d = &made["drive_calibration"];
    assert_eq!(d["method"], "auto", "{made}");
    // The joint runs on the model calibration and has an IMU: the IMU says when it is straight.
    assert_eq!(made["straight_by"], "imu", "{made}");
    assert!(made["bend_deg"].as_f64().expect("bend") <= 2.0, "{made}");
    let codes: Vec<u16> = d["idrive"].as_array().expect("idrive").iter().map(|v| v.as_u64().expect("code") as u16).collect();
    for (ch, code) in codes.iter().enumerate() {
        let rp = d["rp_ohm"][ch].as_f64().expect("rp");
        assert!((rp - bellows_device::ldc1614::drive::rp_for_idrive(*code)).abs() < 1e-6 * rp, "{made}");
    }
    assert!(d["made_at"].as_str().is_some_and(|t| t.ends_with('Z')), "{made}");
    let cfg = ok_json(&url, &["device", "config", "--json"]);
    assert_eq!(cfg["drive_calibration"], *d);
    // A manual code is stored the same way.
    let manual = ok_json(&url, &["device", "config", "--idrive", "3", "--json"]);
    assert_eq!(manual["drive_calibration"]["method"], "manual", "{manual}");
    assert_eq!(manual["drive_calibration"]["idrive"], serde_json::json!([3, 3, 3, 3]));
    // On a measured calibration the pose decides. The model's polynomials,
    // uploaded as if measured, read the mock's as-built coils as a bend of
    // several degrees at rest: the calibration times out and says so.
    let g = bellows_model::geometry::JointGeometry::default();
    let (cal, _) = bellows_model::estimator::JointCalibration::from_model(&g).expect("model");
    let doc = bellows_model::document::CalibrationDocument::new(&cal, &g, [104e-12; 4], Default::default(), Default::default());
    let file = scratch_dir("drive-cal").join("cal.json");
    std::fs::write(&file, serde_json::to_string(&doc).expect("json")).expect("write");
    assert!(bellows(&url, &["calib", "upload", file.to_str().expect("utf-8"), "--activate", "--force"]).status.success());
    let late = bellows(&url, &["device", "calibrate-drive", "--timeout", "1"]);
    let err = String::from_utf8_lossy(&late.stderr);
    assert!(!late.status.success() && err.contains("within 2° of straight") && err.contains("proximal"), "{err}");
    server.stop().await.expect("clean stop");
    // The next server on the same database applies it at connection.
    let server = bellows_e2e::spawn_server_on(Config::default_mock(), db).await;
    let mut c = client(&server.url()).await;
    first_pose(&mut c, "joint0").await;
    let cfg = ok_json(&server.url(), &["device", "config", "--json"]);
    assert_eq!(cfg["drive_calibration"]["method"], "manual", "{cfg}");
    assert!(cfg["channels"].as_array().expect("channels").iter().all(|ch| ch["idrive"] == 3), "{cfg}");
    server.stop().await.expect("clean stop");
}

/// A server that dies in the middle of a capture: the CLI exits 3
/// (unavailable), as for any server it cannot reach, not 1.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_server_dying_mid_capture_exits_3() {
    let dir = scratch_dir("dies");
    let (mut server, url) = bellows_e2e::spawn_bellowsd(&dir, &[]).await;
    let mut c = client(&url).await;
    first_pose(&mut c, "joint0").await;
    let capture = Command::new(bellows_e2e::workspace_bin("bellows").expect("bellows"))
        .args(["--server", &url, "calib", "capture", "--duration-s", "60", "--json"])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("capture starts");
    tokio::time::sleep(Duration::from_millis(1500)).await;
    server.0.kill().expect("SIGKILL");
    let _ = server.0.wait();
    let out = tokio::task::spawn_blocking(move || capture.wait_with_output()).await.expect("joins").expect("waits");
    assert_eq!(out.status.code(), Some(3), "{}", String::from_utf8_lossy(&out.stderr));
}

/// A Python with pyarrow, for reading the Parquet export as a user's pandas
/// would: `BELLOWS_PYTHON` (CI makes a venv with pyarrow and sets it), or
/// `python3` if it has pyarrow. Without one the check is skipped with a
/// message, except under `CI=true`, where nothing may skip.
fn python_with_pyarrow() -> Option<String> {
    let candidates = std::env::var("BELLOWS_PYTHON").ok().into_iter().chain(["python3".to_string()]);
    for py in candidates {
        let ok = Command::new(&py).args(["-c", "import pyarrow"]).output().is_ok_and(|o| o.status.success());
        if ok {
            return Some(py);
        }
    }
    assert!(
        std::env::var("CI").as_deref() != Ok("true"),
        "CI=true: a Python with pyarrow is required (set BELLOWS_PYTHON; .ci/run makes one)"
    );
    eprintln!("skipping the pyarrow check: no Python with pyarrow (set BELLOWS_PYTHON to one, e.g. a venv with `pip install pyarrow`)");
    None
}

/// A controlled run exported as CSV, JSON lines and Parquet: every column,
/// the same rows in each, values where they exist and nothing (never 0)
/// where they do not, and Parquet types that pyarrow reads without options.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_controlled_run_exports_every_column_in_csv_jsonl_and_parquet() {
    let (server, _c) = serving(Config::default_mock()).await;
    let url = server.url();
    let hold = bellows(&url, &["control", "hold", "--v-deg", "5", "--seconds", "1"]);
    assert!(hold.status.success(), "{}", String::from_utf8_lossy(&hold.stderr));
    let runs = ok_json(&url, &["runs", "list", "--json"]);
    let id = runs.as_array().expect("array").iter().find(|r| r["label"] == "bellows control hold").expect("the run")["run_id"]
        .as_i64()
        .expect("id")
        .to_string();
    let dir = scratch_dir("export");
    let path = |ext: &str| dir.join(format!("run.{ext}")).to_str().expect("utf-8").to_string();
    for (format, ext) in [("csv", "csv"), ("jsonl", "jsonl"), ("parquet", "parquet")] {
        let out = bellows(&url, &["runs", "export", &id, "--format", format, "--out", &path(ext)]);
        assert!(out.status.success(), "{format}: {}", String::from_utf8_lossy(&out.stderr));
    }
    // A run that does not exist: an error, and neither the file nor its partial one.
    let missing = bellows(&url, &["runs", "export", "987654", "--format", "csv", "--out", &path("missing.csv")]);
    assert!(!missing.status.success());
    assert!(!std::path::Path::new(&path("missing.csv")).exists() && !std::path::Path::new(&path("missing.csv.partial")).exists());
    assert!(std::fs::read_dir(&dir).expect("the dir").flatten().all(|e| !e.file_name().to_string_lossy().ends_with(".partial")));
    let names: Vec<String> = bellows_client::export::columns().into_iter().map(|c| c.name).collect();
    // CSV.
    let csv = std::fs::read_to_string(path("csv")).expect("csv");
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().expect("header").split(',').collect();
    assert_eq!(header, names);
    let rows: Vec<Vec<&str>> = lines.map(|l| l.split(',').collect()).collect();
    assert!(rows.len() > 100, "{} rows", rows.len());
    let col = |name: &str| header.iter().position(|h| *h == name).expect(name);
    let filled = |name: &str| rows.iter().filter(|r| !r[col(name)].is_empty()).count();
    for name in
        ["u_setpoint_rad", "p1_cmd_pa", "p4_ack_pa", "imu_qw", "u_imu_rad", "u_overall_rad", "tip_z_m", "ch0_frequency_hz", "t_s", "valid"]
    {
        assert!(filled(name) * 10 >= rows.len() * 9, "{name} is filled in only {} of {} rows", filled(name), rows.len());
    }
    assert!(rows.iter().all(|r| r[col("calibration_version")] == "0"), "the model default is version 0");
    assert!(rows.iter().all(|r| r[col("time")].ends_with('Z')));
    // Commanded pressures are the controller's, not zeros.
    assert!(rows.iter().any(|r| r[col("p1_cmd_pa")].parse::<f64>().is_ok_and(|p| p > 1e5)));
    // JSON lines: the same rows and keys, null where the CSV is empty.
    let jsonl = std::fs::read_to_string(path("jsonl")).expect("jsonl");
    let objs: Vec<serde_json::Value> = jsonl.lines().map(|l| serde_json::from_str(l).expect("a JSON object")).collect();
    assert_eq!(objs.len(), rows.len());
    for (o, r) in objs.iter().zip(&rows) {
        assert_eq!(o.as_object().expect("object").len(), names.len());
        assert_eq!(o["held"].is_null(), r[col("held")].is_empty());
    }
    // Parquet, read as pandas would.
    if let Some(py) = python_with_pyarrow() {
        let script = "import json, sys, pyarrow.parquet as pq\nt = pq.read_table(sys.argv[1])\nprint(json.dumps({'rows': t.num_rows, 'types': {f.name: str(f.type) for f in t.schema}, 'null_setpoints': t.column('u_setpoint_rad').null_count}))";
        let out = Command::new(&py).args(["-c", script, &path("parquet")]).output().expect("python runs");
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let got: serde_json::Value = serde_json::from_slice(&out.stdout).expect("JSON from python");
        assert_eq!(got["rows"], rows.len());
        let types = &got["types"];
        assert_eq!(types.as_object().expect("types").len(), names.len());
        for (name, ty) in [
            ("time", "timestamp[us, tz=UTC]"),
            ("t_s", "double"),
            ("sequence", "uint64"),
            ("ch0_quality", "uint16"),
            ("ch0_raw", "uint32"),
            ("ch0_flags", "string"),
            ("valid", "bool"),
            ("p1_ack_pa", "double"),
        ] {
            assert_eq!(types[name], ty, "{name}");
        }
        let empty_setpoints = rows.iter().filter(|r| r[col("u_setpoint_rad")].is_empty()).count();
        assert_eq!(got["null_setpoints"], empty_setpoints, "absent values are null in Parquet as they are empty in CSV");
    }
    server.stop().await.expect("clean stop");
}

/// A run a calibration was made from is not deleted unless forced; once it
/// is, the calibration's provenance says "deleted run N" (the document is not
/// rewritten, and the id is never given to another run). Version 0 is
/// explained, not "not found".
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn provenance_never_names_another_run_and_version_0_is_explained() {
    let (server, _c) = serving(Config::default_mock()).await;
    let url = server.url();
    let run = ok_json(&url, &["runs", "start", "--joint", "joint0", "--label", "capture", "--json"])["run_id"].as_i64().expect("id");
    assert!(bellows(&url, &["runs", "stop", &run.to_string()]).status.success());
    let g = bellows_model::geometry::JointGeometry::default();
    let (cal, _) = bellows_model::estimator::JointCalibration::from_model(&g).expect("model");
    let provenance = bellows_model::document::Provenance { method: "test".into(), source_runs: vec![run], ..Default::default() };
    let doc = bellows_model::document::CalibrationDocument::new(&cal, &g, [104e-12; 4], provenance, Default::default());
    let file = scratch_dir("provenance").join("cal.json");
    std::fs::write(&file, serde_json::to_string(&doc).expect("json")).expect("write");
    assert!(bellows(&url, &["calib", "upload", file.to_str().expect("utf-8")]).status.success());
    let refused = bellows(&url, &["runs", "delete", &run.to_string()]);
    let err = String::from_utf8_lossy(&refused.stderr);
    assert!(!refused.status.success() && err.contains("joint0 version 1 (fitted on it)"), "{err}");
    assert!(bellows(&url, &["runs", "delete", &run.to_string(), "--force"]).status.success());
    let show = bellows(&url, &["calib", "show", "1"]);
    assert!(
        String::from_utf8_lossy(&show.stdout).contains(&format!("fitted on deleted run {run}")),
        "{}",
        String::from_utf8_lossy(&show.stdout)
    );
    let next = ok_json(&url, &["runs", "start", "--joint", "joint0", "--label", "after", "--json"])["run_id"].as_i64().expect("id");
    assert!(next > run, "run {next} reuses an id");
    for args in [&["calib", "show", "0"][..], &["calib", "plot", "0", "--out", "x.png"], &["calib", "export", "0"]] {
        let cmd = args[1];
        let out = bellows(&url, args);
        assert_eq!(out.status.code(), Some(2), "calib {cmd} 0");
        assert!(String::from_utf8_lossy(&out.stderr).contains("generated from the joint's model"), "calib {cmd} 0");
    }
    server.stop().await.expect("clean stop");
}

/// Reads one line of `bellows ARGS`' stdout, closes it, and returns how the command ended.
fn first_line_then_close(args: &[&str]) -> (String, std::process::Output) {
    use std::io::BufRead;
    let mut child = Command::new(bellows_e2e::workspace_bin("bellows").expect("bellows"))
        .args(args)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("starts");
    let mut line = String::new();
    std::io::BufReader::new(child.stdout.take().expect("stdout")).read_line(&mut line).expect("a line");
    // The reader is dropped here: the pipe is closed, as `| head -1` closes it.
    (line, child.wait_with_output().expect("ends"))
}

/// The CLI as a researcher pipes and types it: a closed stdout ends a command
/// quietly, an address without a scheme works, and an unknown joint's error
/// names the joints there are.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn pipes_bare_addresses_and_unknown_joints_behave() {
    let (server, _c) = serving(Config::default_mock()).await;
    let url = server.url();
    let run = ok_json(&url, &["runs", "start", "--joint", "joint0", "--label", "pipe", "--json"])["run_id"].as_i64().expect("id");
    tokio::time::sleep(Duration::from_millis(600)).await;
    assert!(bellows(&url, &["runs", "stop", &run.to_string()]).status.success());
    for args in [
        vec!["--server", &url, "runs", "read", &run.to_string(), "--json"],
        vec!["--server", &url, "pose", "--follow", "--json", "--rate", "100"],
    ] {
        let (line, out) = tokio::task::spawn_blocking({
            let args: Vec<String> = args.iter().map(|s| s.to_string()).collect();
            move || first_line_then_close(&args.iter().map(String::as_str).collect::<Vec<_>>())
        })
        .await
        .expect("joins");
        assert!(line.starts_with('{'), "{args:?}: {line}");
        assert_eq!(out.status.code(), Some(0), "{args:?}: {}", String::from_utf8_lossy(&out.stderr));
        assert!(out.stderr.is_empty(), "{args:?} complained: {}", String::from_utf8_lossy(&out.stderr));
    }
    let bare = url.trim_start_matches("http://");
    assert!(bellows(bare, &["joints"]).status.success(), "an address without a scheme");
    // Nothing listening: exit 3, and the hint says what to start.
    let port = std::net::TcpListener::bind("127.0.0.1:0").expect("port").local_addr().expect("addr").port();
    let dead = bellows(&format!("127.0.0.1:{port}"), &["joints"]);
    assert_eq!(dead.status.code(), Some(3));
    assert!(String::from_utf8_lossy(&dead.stderr).contains("is bellowsd running?"), "{}", String::from_utf8_lossy(&dead.stderr));
    let unknown = bellows(&url, &["pose", "--joint", "elbow"]);
    assert_eq!(unknown.status.code(), Some(6));
    assert!(String::from_utf8_lossy(&unknown.stderr).contains("this server has joint0"), "{}", String::from_utf8_lossy(&unknown.stderr));
    server.stop().await.expect("clean stop");
}

/// The documented exit codes: 3 for a server that is down, from the
/// experiment commands too; 1, not 2, for a file that cannot be written.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn exit_codes_say_what_failed() {
    let port = std::net::TcpListener::bind("127.0.0.1:0").expect("port").local_addr().expect("addr").port();
    let down = bellows(&format!("127.0.0.1:{port}"), &["experiment", "track", "--realtime", "--json"]);
    assert_eq!(down.status.code(), Some(3), "{}", String::from_utf8_lossy(&down.stderr));
    let (server, _c) = serving(Config::default_mock()).await;
    let url = server.url();
    let run = ok_json(&url, &["runs", "start", "--joint", "joint0", "--label", "x", "--json"])["run_id"].as_i64().expect("id").to_string();
    assert!(bellows(&url, &["runs", "stop", &run]).status.success());
    let unwritable = bellows(&url, &["runs", "export", &run, "--format", "csv", "--out", "/nonexistent-dir/run.csv"]);
    assert_eq!(unwritable.status.code(), Some(1), "{}", String::from_utf8_lossy(&unwritable.stderr));
    assert_eq!(bellows(&url, &["runs", "show", "999999"]).status.code(), Some(6));
    assert_eq!(bellows(&url, &["calib", "show", "0"]).status.code(), Some(2));
    server.stop().await.expect("clean stop");
}

/// `experiment track --realtime` sets the server's k_d for its payload and
/// puts it back on every path: here its session cannot open (another holds
/// the joint), and k_d is as it was.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_realtime_experiment_restores_k_d_when_it_fails() {
    let (server, c) = serving(Config::default_mock()).await;
    let url = server.url();
    let before = ok_json(&url, &["control", "config", "--json"])["k_d"].as_f64().expect("k_d");
    let holder = c.open_control("joint0", pb::FeedbackSource::Inductance, None, "in the way").await.expect("opens");
    let out = bellows(&url, &["experiment", "track", "--realtime", "--payload-kg", "9", "--json"]);
    assert!(!out.status.success(), "the session cannot open while another holds the joint");
    assert!(String::from_utf8_lossy(&out.stderr).contains("controlled by"), "{}", String::from_utf8_lossy(&out.stderr));
    assert_eq!(ok_json(&url, &["control", "config", "--json"])["k_d"].as_f64(), Some(before), "k_d restored");
    drop(holder);
    // Steps too short to score are refused before anything changes.
    let short = bellows(&url, &["experiment", "track", "--realtime", "--realtime-step-s", "6"]);
    assert!(String::from_utf8_lossy(&short.stderr).contains("must be 10 to 600"), "{}", String::from_utf8_lossy(&short.stderr));
    server.stop().await.expect("clean stop");
}
