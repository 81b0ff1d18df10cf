//! Conversions between the domain types and the `bellows.v1` messages, in
//! one place so that units and conventions are decided once.

use std::time::{Duration, SystemTime};

use bellows_device::ldc1614::{ChannelConfig, ClockSource, LdcConfig};
use bellows_device::link::{LinkSample, LinkState};
use bellows_proto::v1 as pb;

use crate::error::ServerError;

pub use crate::sample::{timestamp, timestamp_from_us};

fn duration(d: Duration) -> prost_types::Duration {
    prost_types::Duration { seconds: d.as_secs() as i64, nanos: d.subsec_nanos() as i32 }
}

/// The API's device state, its reason and the firmware version.
pub fn device_state(s: &LinkState) -> (pb::DeviceState, String, String) {
    match s {
        LinkState::Connecting => (pb::DeviceState::Connecting, String::new(), String::new()),
        LinkState::Connected(info) => {
            let f = info.firmware;
            (pb::DeviceState::Connected, String::new(), format!("{}.{}.{}", f[0], f[1], f[2]))
        }
        LinkState::Reconnecting { reason, attempt } => {
            (pb::DeviceState::Reconnecting, format!("{reason} (attempt {attempt})"), String::new())
        }
        LinkState::Failed { reason } => (pb::DeviceState::Failed, reason.clone(), String::new()),
        LinkState::Stopped => (pb::DeviceState::Stopped, "server shutting down".into(), String::new()),
    }
}

/// The LDC1614 configuration as the API shows it.
pub fn ldc_to_proto(c: &LdcConfig) -> pb::LdcConfig {
    let (clock_hz, external) = match c.clock {
        ClockSource::External { f_clk_hz } => (f_clk_hz, true),
        ClockSource::Internal { f_clk_hz } => (f_clk_hz, false),
    };
    let budget = c.read_budget();
    pb::LdcConfig {
        clock_hz,
        external_clock: external,
        channels: c
            .channels
            .iter()
            .map(|ch| pb::LdcChannelConfig {
                rcount: u32::from(ch.rcount),
                settlecount: u32::from(ch.settlecount),
                offset: u32::from(ch.offset),
                fin_divider: u32::from(ch.fin_divider),
                fref_divider: u32::from(ch.fref_divider),
                idrive: u32::from(ch.idrive),
            })
            .collect(),
        max_sensor_frequency_hz: c.max_sensor_hz,
        error_config: u32::from(c.error_config),
        set_period: Some(duration(Duration::from_secs_f64(c.set_period_s().max(0.0)))),
        min_sensor_frequency_hz: c.min_sensor_hz,
        sets_read_whole: budget.whole(),
        read_slack_us: budget.slack_s * 1e6,
    }
}

fn field16(what: &str, ch: usize, v: u32) -> Result<u16, ServerError> {
    u16::try_from(v).map_err(|_| ServerError::InvalidArgument(format!("channel {ch}: {what} {v} does not fit its 16-bit register")))
}

/// An LDC1614 configuration from the API, validated against the datasheet.
pub fn ldc_from_proto(p: &pb::LdcConfig) -> Result<LdcConfig, ServerError> {
    if p.channels.len() != 4 {
        return Err(ServerError::InvalidArgument(format!("ldc_config needs 4 channels, got {}", p.channels.len())));
    }
    let mut channels = [ChannelConfig::default(); 4];
    for (i, (slot, c)) in channels.iter_mut().zip(&p.channels).enumerate() {
        *slot = ChannelConfig {
            rcount: field16("rcount", i, c.rcount)?,
            settlecount: field16("settlecount", i, c.settlecount)?,
            offset: field16("offset", i, c.offset)?,
            fin_divider: field16("fin_divider", i, c.fin_divider)?,
            fref_divider: field16("fref_divider", i, c.fref_divider)?,
            idrive: field16("idrive", i, c.idrive)?,
        };
    }
    let clock =
        if p.external_clock { ClockSource::External { f_clk_hz: p.clock_hz } } else { ClockSource::Internal { f_clk_hz: p.clock_hz } };
    let cfg = LdcConfig {
        clock,
        channels,
        max_sensor_hz: p.max_sensor_frequency_hz,
        min_sensor_hz: if p.min_sensor_frequency_hz == 0.0 { LdcConfig::default().min_sensor_hz } else { p.min_sensor_frequency_hz },
        error_config: u16::try_from(p.error_config)
            .map_err(|_| ServerError::InvalidArgument(format!("error_config {} does not fit its 16-bit register", p.error_config)))?,
    };
    cfg.validate()?;
    Ok(cfg)
}

/// A raw sample as StreamRaw sends it.
pub fn raw_to_proto(sequence: u64, epoch: u64, acquired: SystemTime, s: &LinkSample, missed: u64) -> pb::StreamRawResponse {
    pb::StreamRawResponse {
        sequence,
        epoch,
        bridge_sequence: s.bridge_seq,
        acquired_time: Some(timestamp(acquired)),
        status: u32::from(s.status),
        channels: s.channels.iter().map(|c| raw_channel(c.raw, c.code, c.frequency_hz, c.inductance_h, c.quality)).collect(),
        missed,
    }
}

/// One channel of a raw sample, as StreamRaw and the MCAP export's
/// `/JOINT/raw` send it: the flags by name, and whether they reject the value.
pub fn raw_channel(
    raw: u32,
    code: u32,
    frequency_hz: Option<f64>,
    inductance_h: Option<f64>,
    quality: bellows_device::ldc1614::Quality,
) -> pb::RawChannel {
    pb::RawChannel {
        raw,
        code,
        frequency_hz,
        inductance_h,
        flags: quality.names().into_iter().map(String::from).collect(),
        rejected: quality.rejects(),
    }
}

/// Loop timing for the API.
pub fn timing_to_proto(t: &crate::control::TimingSummary) -> pb::ControlTiming {
    pb::ControlTiming {
        ticks: t.ticks,
        overruns: t.overruns,
        jitter_p50_us: t.jitter_p50_us,
        jitter_p99_us: t.jitter_p99_us,
        sample_to_command_p50_us: t.sample_to_command_p50_us,
        sample_to_command_p99_us: t.sample_to_command_p99_us,
        ticks_dropped: t.ticks_dropped,
        commands_coalesced: t.commands_coalesced,
    }
}

/// A request's optional duration: `default` when unset, an error naming
/// `what` when outside `range` (seconds).
pub fn bounded_duration(
    d: &Option<prost_types::Duration>,
    what: &str,
    default: Duration,
    range: (f64, f64),
) -> Result<Duration, ServerError> {
    let Some(d) = d else { return Ok(default) };
    let s = d.seconds as f64 + f64::from(d.nanos) * 1e-9;
    if !(range.0..=range.1).contains(&s) {
        return Err(ServerError::InvalidArgument(format!("{what} {s} s must be {} to {} s", range.0, range.1)));
    }
    Ok(Duration::from_secs_f64(s))
}

fn duration_from_proto(what: &str, d: &Option<prost_types::Duration>) -> Result<std::time::Duration, ServerError> {
    let d = d.as_ref().ok_or_else(|| ServerError::InvalidArgument(format!("controller: {what} is missing")))?;
    if d.seconds < 0 || d.nanos < 0 || d.nanos >= 1_000_000_000 {
        return Err(ServerError::InvalidArgument(format!("controller: {what} must be a non-negative duration")));
    }
    Ok(std::time::Duration::new(d.seconds as u64, d.nanos as u32))
}

/// The controller configuration for the API.
pub fn control_to_proto(c: &crate::control::ControlSettings) -> pb::ControllerConfig {
    pb::ControllerConfig {
        a_p_pa_per_rad: c.law.a_p_pa_per_rad,
        p_base_pa: c.law.p_base_pa,
        k_p_per_s: c.law.k_p_per_s,
        k_d: c.law.k_d,
        loop_period: Some(duration(std::time::Duration::from_secs_f64(c.law.period_s))),
        p_max_pa: c.law.p_max_pa,
        derivative_ticks: c.law.derivative_ticks as u32,
        deadman: Some(duration(c.deadman)),
        safe_state: match c.safe_state {
            crate::control::SafePolicy::Base => pb::SafeStatePolicy::Base,
            crate::control::SafePolicy::Hold => pb::SafeStatePolicy::Hold,
        } as i32,
        max_sample_age: Some(duration(c.max_sample_age)),
        fault_hold: Some(duration(c.fault_hold)),
    }
}

/// A controller configuration from the API, checked against the regulators' `limit_pa`.
pub fn control_from_proto(p: &pb::ControllerConfig, limit_pa: f64) -> Result<crate::control::ControlSettings, ServerError> {
    let safe_state = match pb::SafeStatePolicy::try_from(p.safe_state) {
        Ok(pb::SafeStatePolicy::Base) => crate::control::SafePolicy::Base,
        Ok(pb::SafeStatePolicy::Hold) => crate::control::SafePolicy::Hold,
        _ => return Err(ServerError::InvalidArgument(format!("controller: safe_state {} is not BASE or HOLD", p.safe_state))),
    };
    let s = crate::control::ControlSettings {
        law: bellows_model::control::ControllerConfig {
            a_p_pa_per_rad: p.a_p_pa_per_rad,
            p_base_pa: p.p_base_pa,
            k_p_per_s: p.k_p_per_s,
            k_d: p.k_d,
            period_s: duration_from_proto("loop_period", &p.loop_period)?.as_secs_f64(),
            p_max_pa: p.p_max_pa,
            derivative_ticks: p.derivative_ticks as usize,
        },
        deadman: duration_from_proto("deadman", &p.deadman)?,
        safe_state,
        max_sample_age: duration_from_proto("max_sample_age", &p.max_sample_age)?,
        fault_hold: duration_from_proto("fault_hold", &p.fault_hold)?,
    };
    s.validate(limit_pa)?;
    Ok(s)
}

/// What a run's samples need from the run to be turned into rows.
#[derive(Debug, Clone, Copy)]
pub struct RunContext {
    /// The run's start, µs since 1970 (for `t_s`).
    pub started_us: i64,
    /// How its records are judged again.
    pub replay: crate::sample::ReplayContext,
}

impl RunContext {
    /// The context of `run`, with the geometry of its configuration snapshot
    /// (the default geometry if the snapshot cannot be read).
    pub fn of(run: &crate::store::Run) -> Self {
        let h_m = run.cable_length_m().unwrap_or_else(|| bellows_model::geometry::JointGeometry::default().cable_length_m);
        let fallback = run.calibrations().last().copied().unwrap_or(0);
        let shape = crate::sample::JointShape { h_m, arm_length_m: None };
        RunContext {
            started_us: run.started_at_us,
            replay: crate::sample::ReplayContext { epoch: 0, shape, fallback_calibration: fallback },
        }
    }

    /// A stored sample's row: every column, computed once by its judged sample.
    pub fn row(&self, rec: &crate::store::record::SampleRecord, omit_raw: bool) -> bellows_proto::columns::Row {
        crate::sample::JudgedSample::from_record(*rec, &self.replay).row(self.started_us, omit_raw)
    }
}

fn run_state_to_proto(s: crate::store::RunState) -> pb::RunState {
    match s {
        crate::store::RunState::Running => pb::RunState::Running,
        crate::store::RunState::Completed => pb::RunState::Completed,
        crate::store::RunState::Interrupted => pb::RunState::Interrupted,
        crate::store::RunState::Failed => pb::RunState::Failed,
    }
}

/// A run as the API shows it; a running run's duration is up to `now_us`
/// (the store's clock).
pub fn run_to_proto(r: &crate::store::Run, now_us: i64) -> pb::Run {
    let end = r.ended_at_us.unwrap_or(now_us);
    pb::Run {
        run_id: r.run_id,
        joint: r.joint.clone(),
        label: r.label.clone(),
        notes: r.notes.clone(),
        started_by: r.started_by.clone(),
        start_time: Some(timestamp_from_us(r.started_at_us)),
        end_time: r.ended_at_us.map(timestamp_from_us),
        state: run_state_to_proto(r.state) as i32,
        calibrations: r.calibrations(),
        config_snapshot_json: r.config_snapshot.clone(),
        sample_count: r.sample_count,
        samples_lost: r.samples_lost,
        writer_lost: r.writer_lost,
        duration_s: (end - r.started_at_us) as f64 * 1e-6,
        rms_imu_error_deg: r.summary.and_then(|s| s.imu_rms_deg),
        imu_samples: r.summary.map_or(0, |s| s.imu_samples),
        rms_tracking_error_deg: r.summary.and_then(|s| s.tracking_rms_deg),
        controlled_samples: r.summary.map_or(0, |s| s.controlled_samples),
        has_error_summary: r.summary.is_some(),
    }
}

/// The API's summary of a stored version.
pub fn calibration_info(s: &crate::store::StoredCalibration, active: bool) -> pb::CalibrationInfo {
    let doc: Option<bellows_model::document::CalibrationDocument> = serde_json::from_str(&s.document).ok();
    let ranges = doc.as_ref().map(|d| d.inductance_range_h());
    pb::CalibrationInfo {
        joint: s.joint.clone(),
        version: s.version,
        content_hash: s.content_hash.clone(),
        create_time: Some(timestamp_from_us(s.created_at_us)),
        author: s.author.clone(),
        method: s.method.clone(),
        source_runs: doc.as_ref().map(|d| d.provenance.source_runs.clone()).unwrap_or_default(),
        holdout_runs: doc.as_ref().map(|d| d.provenance.holdout_runs.clone()).unwrap_or_default(),
        active,
        holdout_orientation_rmse_deg: doc.as_ref().and_then(|d| d.statistics.holdout_orientation_rmse_deg),
        inductance_min_h: ranges.map(|r| r.iter().map(|x| x.min).collect()).unwrap_or_default(),
        inductance_max_h: ranges.map(|r| r.iter().map(|x| x.max).collect()).unwrap_or_default(),
        verified_holdout_rmse_deg: s.verified_holdout_rmse_deg,
        foreign_runs: doc
            .as_ref()
            .map(|d| {
                let referenced: std::collections::BTreeSet<i64> = s.referenced_runs.iter().copied().collect();
                let ids: std::collections::BTreeSet<i64> = d
                    .provenance
                    .source_runs
                    .iter()
                    .chain(&d.provenance.holdout_runs)
                    .copied()
                    .filter(|id| !referenced.contains(id))
                    .collect();
                ids.into_iter().collect()
            })
            .unwrap_or_default(),
    }
}

/// The DAC's read-back as the API reports it.
pub fn dac_to_proto(d: &bellows_device::dac::DacReadback) -> pb::DacState {
    let reg = |c: &bellows_device::dac::DacChannel| pb::DacRegister {
        code: u32::from(c.code),
        vref_internal: c.vref_internal,
        gain2: c.gain2,
        pd: u32::from(c.pd),
    };
    pb::DacState {
        input: d.input.iter().map(reg).collect(),
        eeprom: d.eeprom.iter().map(reg).collect(),
        ready: d.ready,
        powered: d.powered,
        eeprom_vented: d.eeprom_vented(),
        output_v: d
            .input
            .iter()
            .map(|c| {
                let full = if c.vref_internal { if c.gain2 { 4.096 } else { 2.048 } } else { 5.0 };
                if c.pd != 0 { 0.0 } else { full * f64::from(c.code) / 4096.0 }
            })
            .collect(),
    }
}

/// A joint's state as the API reports it.
pub fn joint_to_proto(j: &crate::joint::JointRuntime) -> pb::Joint {
    let state = j.link().state().borrow().clone();
    let (device_state, reason, firmware) = device_state(&state);
    let c = j.link().counters();
    let cal = j.calibration().clone();
    pb::Joint {
        name: j.config().name.clone(),
        device_state: device_state as i32,
        device_state_reason: reason,
        bridge_firmware: firmware,
        ldc_config: Some(ldc_to_proto(&j.link().ldc_config())),
        active_calibration: cal.version,
        calibration_is_model_default: cal.model_default,
        counters: Some(pb::JointCounters {
            samples: c.samples,
            crc_errors: c.crc_errors,
            malformed_frames: c.malformed,
            sequence_gaps: c.sequence_gaps,
            samples_lost: c.samples_lost,
            bridge_overflows: c.bridge_overflows,
            reconnects: c.reconnects,
            subscriber_drops: j.subscriber_drops(),
            watchdog_trips: c.watchdog_trips,
            i2c_errors: c.i2c_errors,
            bus_recoveries: c.bus_recoveries,
            bridge_reboots: c.bridge_reboots,
            chip_reconfigures: c.chip_reconfigures,
            bridge_restarts: c.bridge_restarts,
        }),
        bridge: Some({
            let scope = j.link().scope().unwrap_or_default();
            pb::BridgeBoot {
                boots: c.boots,
                firmware_boot_count: j.link().boot().map_or(0, |b| u32::from(b.boot_count)),
                reset_cause: j.link().boot().map(|b| b.cause_name().to_string()).unwrap_or_default(),
                int0_edges: u64::from(scope.int0_edges),
                sets_read: u64::from(scope.sets_read),
                intb_low: scope.intb_low != 0,
                register_read_us: scope.register_read_us(),
                edge_to_last_read_max_us: f64::from(scope.edge_to_last_read_max_us),
            }
        }),
        device_path: match &j.config().device {
            crate::config::DeviceSource::Serial(p) => p.display().to_string(),
            crate::config::DeviceSource::Mock { .. } => j.mock().as_ref().map(|m| m.link_path().display().to_string()).unwrap_or_default(),
        },
        epoch: j.epoch(),
        last_sequence: j.last_sequence(),
        control_holder: j.control().holder().unwrap_or_default(),
        control_timing: j.control().timing.lock().unwrap_or_else(|p| p.into_inner()).map(|t| timing_to_proto(&t)),
        commanded_pressure_pa: j
            .link()
            .acknowledged_counts()
            .map(|c| (0..4).map(|ch| j.config().regulators.channels[ch].pressure_pa(c[ch])).collect())
            .unwrap_or_default(),
        measured_pressure_pa: measured_pressures(j),
    }
}

/// P1…P4 from the regulators' monitors in the bridge's last status frame:
/// NaN for a channel with no monitor configured; empty when none has one or
/// no status frame came on this connection.
pub fn measured_pressures(j: &crate::joint::JointRuntime) -> Vec<f64> {
    let channels = &j.config().regulators.channels;
    if channels.iter().all(|c| c.monitor_full_scale_v.is_none()) {
        return Vec::new();
    }
    j.link().monitor_counts().map(|m| (0..4).map(|ch| channels[ch].monitor_pa(m[ch]).unwrap_or(f64::NAN)).collect()).unwrap_or_default()
}

/// A stored drive calibration in the API's form.
pub fn drive_to_proto(d: &crate::store::DriveCalibration) -> pb::DriveCalibration {
    pb::DriveCalibration {
        idrive: d.idrive.iter().map(|&c| u32::from(c)).collect(),
        rp_ohm: d.rp_ohm.to_vec(),
        made_at: Some(timestamp_from_us(d.made_at_us)),
        method: d.method.as_str().to_string(),
    }
}
