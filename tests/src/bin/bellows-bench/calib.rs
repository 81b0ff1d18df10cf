//! `calib`: the calibration fit and the activation hand-over.

use super::*;

/// Times the paper's calibration fit (two-variable, degree 4, both halves)
/// on `n` synthetic samples, median of five; then, on an in-process server
/// with the simulated joint, the time from calling ActivateCalibration to
/// the first pose estimated under the new version, over `activations` swaps.
pub(crate) fn calib(n: usize, activations: usize, json_out: bool) -> Result<()> {
    use bellows_model::document::{CalibrationDocument, Provenance, Statistics};
    use bellows_model::estimator::JointCalibration;
    use bellows_model::experiment::calibrate::{CalibrationSample, PolynomialKind, fit_calibration};
    use bellows_model::geometry::JointGeometry;
    use bellows_model::kinematics::{Bend, bend_rotation};
    if n < 1000 || activations == 0 {
        bail!("--samples must be at least 1000 and --activations at least 1");
    }
    // Synthetic samples: inductances spread over the sensor's range, the IMU a smooth function of them.
    let mut rng = bellows_model::sim::rng::SimRng::new(42);
    let samples: Vec<CalibrationSample> = (0..n)
        .map(|_| {
            let l: [f64; 4] = std::array::from_fn(|_| rng.uniform_in(10e-6, 16e-6));
            let u = 0.8 * (l[1] - 13e-6) / 3e-6 + 0.05 * ((l[0] - 13e-6) / 3e-6).powi(2);
            let v = 0.8 * (l[0] - 13e-6) / 3e-6 - 0.05 * ((l[1] - 13e-6) / 3e-6).powi(2);
            CalibrationSample {
                inductance_h: [l[0], l[1], l[0] * 0.98, l[1] * 1.01],
                imu: bend_rotation(Bend { u_rad: u, v_rad: v }),
                truth: None,
            }
        })
        .collect();
    let mut times = Vec::new();
    for _ in 0..5 {
        let t = Instant::now();
        fit_calibration(&samples, PolynomialKind::TwoVariable { degree: 4 })?;
        times.push(t.elapsed().as_secs_f64() * 1e3);
    }
    times.sort_by(f64::total_cmp);
    let fit_ms = times[2];

    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
    let (activation_ms, activation_max_ms) = rt.block_on(async {
        let server = bellows_e2e::spawn_server(bellows_server::config::Config::default_mock()).await;
        let mut c = bellows_e2e::connect_streaming(&server.url(), "joint0").await;
        let g = JointGeometry::default();
        let (cal, _) = JointCalibration::from_model(&g)?;
        let mut cals = c.calibrations();
        // Two versions to swap between; identical documents would be one version.
        for k in 0..2 {
            let doc = CalibrationDocument::new(
                &cal,
                &g,
                [104e-12; 4],
                Provenance { method: format!("bench {k}"), ..Default::default() },
                Statistics::default(),
            );
            let json = serde_json::to_string(&doc)?;
            cals.upload_calibration(pb::UploadCalibrationRequest { joint: "joint0".into(), document_json: json }).await?;
        }
        let mut s = c.stream_pose("joint0", bellows_client::StreamOptions::default(), None).await?;
        let mut lat = Vec::new();
        for k in 0..activations {
            let version = 1 + (k % 2) as u32;
            let t = Instant::now();
            // Force: the bench's documents are uploaded, so unverified; it times the hand-over, not the gate.
            cals.activate_calibration(pb::ActivateCalibrationRequest { joint: "joint0".into(), version, force: true }).await?;
            loop {
                let m = tokio::time::timeout(Duration::from_secs(5), s.message()).await??.context("stream ended")?;
                if let Some(pb::stream_pose_response::Event::Pose(p)) = m.event
                    && p.calibration == version
                {
                    lat.push(t.elapsed().as_secs_f64() * 1e3);
                    break;
                }
            }
        }
        server.stop().await?;
        lat.sort_by(f64::total_cmp);
        anyhow::Ok((percentile(&lat, 0.5), lat.last().copied().unwrap_or(f64::NAN)))
    })?;
    print_report(
        &json!({
            "fit_200k_ms": fit_ms,
            "fit_samples": n,
            "activation_ms": activation_ms,
            "activation_max_ms": activation_max_ms,
            "activations": activations,
        }),
        json_out,
    )
}
