//! The `bellows` binary as a user runs it: exit codes, JSON field names, errors.

use std::process::{Command, Output};

use serde_json::Value;

fn bellows(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_bellows")).args(args).output().expect("the bellows binary runs")
}

/// Runs a command that must succeed and print one JSON object.
fn json(args: &[&str]) -> Value {
    let out = bellows(args);
    assert!(out.status.success(), "{args:?} failed: {}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8(out.stdout).expect("utf-8");
    assert_eq!(text.lines().count(), 1, "one JSON object on one line: {text}");
    serde_json::from_str(&text).expect("valid JSON")
}

fn num(v: &Value, key: &str) -> f64 {
    v[key].as_f64().unwrap_or_else(|| panic!("{key} missing or not a number in {v}"))
}

#[test]
fn table1_json_has_the_papers_rows() {
    let v = json(&["model", "table1", "--json"]);
    let rows = v["rows"].as_array().expect("rows array");
    assert_eq!(rows.len(), 4);
    for key in ["rmse_deg", "r2", "paper_rmse_deg", "paper_r2", "terms"] {
        num(&rows[0], key);
    }
    assert_eq!(rows[0]["regression"], "v_a = f(L1a)");
    assert_eq!(rows[2]["terms"], 15);
    assert_eq!(num(&rows[0], "paper_rmse_deg"), 0.323);
    // Rows 1–3 within 25 % of the paper.
    for row in &rows[..3] {
        let (ours, paper) = (num(row, "rmse_deg"), num(row, "paper_rmse_deg"));
        assert!((ours - paper).abs() <= 0.25 * paper, "{row}");
    }
    // Rows 3 and 4 again with the 25-term tensor basis: better, row 4 still behind row 3.
    let tensor = v["tensor_rows"].as_array().expect("tensor_rows array");
    assert_eq!(tensor.len(), 2);
    assert_eq!(tensor[1]["terms"], 25);
    assert!(num(&tensor[1], "rmse_deg") < num(&rows[3], "rmse_deg"));
    assert!(num(&tensor[1], "rmse_deg") > num(&tensor[0], "rmse_deg"));
}

#[test]
fn table2_json_has_three_rows() {
    let v = json(&["model", "table2", "--json"]);
    let rows = v["rows"].as_array().expect("rows array");
    assert_eq!(rows.iter().map(|r| r["circuits"].as_u64()).collect::<Vec<_>>(), vec![Some(1), Some(2), Some(3)]);
    for key in ["d_err_mm", "l_err_mm", "theta_err_deg", "paper_d_err_mm", "paper_l_err_mm", "paper_theta_err_deg"] {
        num(&rows[1], key);
    }
    assert!(num(&rows[0], "d_err_mm").abs() > num(&rows[2], "d_err_mm").abs());
}

#[test]
fn fig6_ratio_is_about_two_orders_of_magnitude() {
    let r = num(&json(&["model", "fig6", "--json"]), "ratio");
    assert!((50.0..500.0).contains(&r), "{r}");
}

#[test]
fn mutual_by_both_methods_agrees() {
    let base = [
        "model",
        "mutual",
        "--c1",
        "0,0,0",
        "--n1",
        "0,0,1",
        "--r1",
        "0.0245",
        "--c2",
        "0.003,-0.002,0.008",
        "--n2",
        "0,0,1",
        "--r2",
        "0.0245",
        "--json",
    ];
    let fast = num(&json(&base), "mutual_h");
    let mut args = base.to_vec();
    args.extend(["--method", "neumann"]);
    let neumann = num(&json(&args), "mutual_h");
    assert!(fast > 0.0 && ((fast - neumann) / neumann).abs() < 1e-9, "{fast} vs {neumann}");
}

#[test]
fn mutual_rejects_a_non_unit_normal_with_a_clear_message() {
    let out = bellows(&[
        "model", "mutual", "--c1", "0,0,0", "--n1", "0,1,1", "--r1", "0.02", "--c2", "0,0,0.01", "--n2", "0,0,1", "--r2", "0.02",
    ]);
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("loop 1") && err.contains("unit vector"), "{err}");
    let out =
        bellows(&["model", "mutual", "--c1", "0,0", "--n1", "0,0,1", "--r1", "0.02", "--c2", "0,0,0.01", "--n2", "0,0,1", "--r2", "0.02"]);
    assert_eq!(out.status.code(), Some(2), "a malformed vector is a usage error");
}

#[test]
fn section_reports_four_inductances_and_frequencies() {
    let v = json(&["model", "section", "--u-rad", "0", "--v-rad", "-0.3", "--json"]);
    let l: Vec<f64> = v["inductance_h"].as_array().expect("array").iter().map(|x| x.as_f64().expect("number")).collect();
    let f: Vec<f64> = v["frequency_hz"].as_array().expect("array").iter().map(|x| x.as_f64().expect("number")).collect();
    assert_eq!((l.len(), f.len()), (4, 4));
    // v < 0 bends towards bellows 3: its coils close up.
    assert!(l[2] > l[0] && f[2] < f[0]);
    // Custom coil positions and turns.
    let v = json(&[
        "model",
        "section",
        "--u-rad",
        "0.1",
        "--v-rad",
        "0",
        "--hs",
        "0.05",
        "--s",
        "0.01,0.02,0.03",
        "--turns",
        "1,3,1",
        "--json",
    ]);
    assert_eq!(v["inductance_h"].as_array().map(Vec::len), Some(4));
    let out = bellows(&["model", "section", "--u-deg", "0", "--v-deg", "0", "--s", "0.01,0.02", "--turns", "1,2,1"]);
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("2 coil positions but 3 turn counts"));
}

#[test]
fn design_reports_the_sensor_figures() {
    let v = json(&["model", "design", "--json"]);
    for key in ["inductance_h", "frequency_hz", "dl_dtheta_h_per_rad", "df_dtheta_hz_per_rad", "q_factor"] {
        num(&v, key);
    }
    let thick = json(&["model", "design", "--coils", "8", "--json"]);
    assert!(num(&thick, "inductance_h") < num(&v, "inductance_h"));
    let out = bellows(&["model", "design", "--loop-radius-m", "-0.01"]);
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("loop radius must be positive"));
}

#[test]
fn experiment_calibrate_json_has_table3s_keys_and_errors_near_a_degree() {
    let v = json(&["experiment", "calibrate", "--calibration-seconds", "30", "--json"]);
    for key in ["one_variable", "two_variable", "two_variable_degree3"] {
        let e = num(&v["rmse_deg"], key);
        // No ordering: one- against two-variable does not hold over seeds (docs/experiments.md).
        assert!(e > 0.1 && e < 2.0, "{key}: {v}");
        num(&v["paper_rmse_deg"], key);
    }
    assert_eq!(num(&v["paper_rmse_deg"], "two_variable"), 1.11);
}

#[test]
fn experiment_robustness_prints_every_effect_with_its_size_and_recoveries() {
    let v = json(&["experiment", "robustness", "--calibration-seconds", "10", "--json"]);
    let effects = v["effects"].as_array().expect("effects");
    let names: Vec<&str> = effects.iter().filter_map(|e| e["name"].as_str()).collect();
    for want in [
        "none",
        "temperature ramp, C0G capacitors",
        "temperature ramp, X7R capacitors",
        "hysteresis and creep",
        "cross-coupling",
        "metal near bellows 1",
        "9 kg payload, left out of the calibration",
    ] {
        assert!(names.contains(&want), "{want} missing from {names:?}");
    }
    for e in effects {
        assert!(!e["size"].as_str().unwrap_or("").is_empty(), "{e}");
        for key in ["rms_deg", "worst_deg", "recalibrated_rms_deg", "antagonist_rms_deg"] {
            let x = num(e, key);
            assert!(x > 0.0 && x < 20.0, "{key}: {e}");
        }
        assert!(num(e, "worst_deg") >= num(e, "rms_deg"), "{e}");
    }
    for bad in [&["experiment", "robustness", "--ramp-k", "-1"][..], &["experiment", "robustness", "--temperature-c", "500"]] {
        let out = bellows(bad);
        assert_eq!(out.status.code(), Some(1), "{bad:?} should be refused");
    }
    // Flags that each row sets itself are refused by name, not taken and ignored.
    let out = bellows(&["experiment", "robustness", "--no-effects", "--capacitors", "x7r", "--temperature-c", "30"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    for flag in ["--no-effects", "--capacitors", "--temperature-c"] {
        assert!(err.contains(flag), "{flag} not named: {err}");
    }
}

#[test]
fn experiment_calibrate_over_seeds_reports_each_results_spread_and_the_true_pose_error() {
    let v = json(&["experiment", "calibrate", "--calibration-seconds", "20", "--seeds", "2", "--json"]);
    // The first seed's report keeps its fields, and gains the error against the true pose.
    for key in ["one_variable", "two_variable", "two_variable_degree3"] {
        num(&v["rmse_deg"], key);
        let t = num(&v["rmse_true_deg"], key);
        assert!(t > 0.0 && t < 10.0, "{v}");
    }
    let o = &v["over_seeds"];
    assert_eq!(o["n"], 2);
    let seeds: Vec<u64> = o["seeds"].as_array().expect("seeds").iter().filter_map(|s| s.as_u64()).collect();
    assert_eq!(seeds.len(), 2);
    assert_eq!(seeds[1], seeds[0] + 1);
    for path in [&o["rmse_deg"]["two_variable"], &o["rmse_true_deg"]["two_variable"]] {
        let (mean, sd, min, max) = (num(path, "mean"), num(path, "sd"), num(path, "min"), num(path, "max"));
        assert!(min <= mean && mean <= max && sd >= 0.0 && min < max, "{o}");
    }
    // The first seed's value is one of the two the spread is made of.
    let first = num(&v["rmse_deg"], "two_variable");
    let spread = &o["rmse_deg"]["two_variable"];
    assert!(first == num(spread, "min") || first == num(spread, "max"), "{o}");
    // The paper's numbers and the echoed configuration are not averaged.
    assert!(o.get("paper_rmse_deg").is_none() && o.get("payloads_kg").is_none() && o.get("fit_samples").is_none(), "{o}");
}

#[test]
fn experiment_calibrate_sweeps_the_imu_noise_and_the_imu_referenced_error_grows_with_it() {
    let v = json(&["experiment", "calibrate", "--calibration-seconds", "20", "--imu-noise-deg", "0,1", "--json"]);
    let sweep = v["imu_noise_sweep"].as_array().expect("a sweep");
    assert_eq!(sweep.len(), 2);
    assert_eq!(num(&sweep[0], "imu_noise_deg"), 0.0);
    assert_eq!(num(&v, "imu_noise_deg"), 0.0, "the report in full is the first noise's");
    let at = |i: usize| num(&sweep[i]["rmse_deg"], "two_variable");
    // 1° per axis adds about 1.4° to the angle between two axes, however good the estimate.
    assert!(at(1) > at(0) + 0.5, "{v}");
    for bad in [
        &["experiment", "lateral", "--imu-noise-deg", "0,1"][..],
        &["experiment", "calibrate", "--imu-noise-deg", "-1"],
        &["experiment", "track", "--realtime", "--seeds", "2"],
        &["experiment", "calibrate", "--seeds", "0"],
    ] {
        let out = bellows(bad);
        assert_ne!(out.status.code(), Some(0), "{bad:?} should be refused");
    }
}

#[test]
fn experiment_track_reads_the_levels_unsigned_unless_told_signed() {
    let v = json(&["experiment", "track", "--calibration-seconds", "20", "--steps", "2", "--repeats", "1", "--json"]);
    assert_eq!(v["levels"], "unsigned", "the paper's most likely reading is the default");
    num(&v, "first_5s_rms_deg");
    // Unsigned steps move between 0°, 30° and 60° only: at most 60° in u and v together.
    assert!(num(&v, "mean_step_deg") <= 60f64.hypot(60.0) + 1e-9, "{v}");
    let s = json(&["experiment", "track", "--calibration-seconds", "20", "--steps", "2", "--repeats", "1", "--levels", "signed", "--json"]);
    assert_eq!(s["levels"], "signed");
}

#[test]
fn experiment_track_json_has_table5s_keys_and_converges() {
    let v = json(&["experiment", "track", "--calibration-seconds", "20", "--steps", "2", "--repeats", "1", "--json"]);
    for key in [
        "payload_kg",
        "first_5s_rms_deg",
        "last_5s_rms_deg",
        "first_5s_true_rms_deg",
        "last_5s_true_rms_deg",
        "paper_first_5s_rms_deg",
        "paper_last_5s_rms_deg",
    ] {
        num(&v, key);
    }
    assert_eq!(v["feedback"], "inductance");
    assert!(num(&v, "first_5s_rms_deg") >= 3.0 * num(&v, "last_5s_rms_deg"), "{v}");
    let bad = bellows(&["experiment", "track", "--realtime", "--compare"]);
    assert_eq!(bad.status.code(), Some(1));
}

#[test]
fn experiment_lateral_json_has_table4s_keys() {
    let v = json(&["experiment", "lateral", "--calibration-seconds", "20", "--repeats", "1", "--json"]);
    for key in ["inductance_entire", "inductance_final", "imu_entire", "imu_final"] {
        num(&v["x_err_mm"], key);
        num(&v["x_mean_err_mm"], key);
        num(&v["paper_x_err_mm"], key);
    }
    for key in ["inductance_entire", "inductance_final"] {
        num(&v["v_err_deg"], key);
        num(&v["paper_v_err_deg"], key);
    }
    assert!(num(&v["x_err_mm"], "inductance_final") <= num(&v["x_err_mm"], "imu_final") / 5.0, "{v}");
}

#[test]
fn a_section_s_coils_are_checked_against_its_own_length() {
    // A whole-cable section (hs = h) may have coils beyond h/2.
    let v = json(&[
        "model",
        "section",
        "--u-deg",
        "0",
        "--v-deg",
        "0",
        "--hs-m",
        "0.197",
        "--s-m",
        "0.02,0.1,0.18",
        "--turns",
        "1,1,1",
        "--json",
    ]);
    assert_eq!(v["inductance_h"].as_array().expect("four").len(), 4);
    // Beyond the section's own length is still refused, naming it.
    let out = bellows(&["model", "section", "--u-deg", "0", "--v-deg", "0", "--hs-m", "0.05", "--s-m", "0.01,0.06", "--turns", "1,1"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("0.05"), "{}", String::from_utf8_lossy(&out.stderr));
}

#[test]
fn model_draw_writes_a_figure_of_the_joint() {
    let out = std::env::temp_dir().join(format!("bellows-draw-{}.png", std::process::id()));
    let r = bellows(&["model", "draw", "--v-deg-proximal", "20", "--v-deg-distal", "-20", "--out", out.to_str().expect("utf-8")]);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let png = std::fs::read(&out).expect("written");
    assert!(png.starts_with(b"\x89PNG") && png.len() > 20_000, "{} bytes", png.len());
    let _ = std::fs::remove_file(&out);
    let bad = bellows(&["model", "draw", "--arm-m", "-1", "--out", "x.png"]);
    assert!(!bad.status.success());
}
