//! Control of a running mock, as `bellows-mock`'s control socket takes it:
//! one command a line, one reply a line. The emulated firmware and the real
//! one in simavr take the same commands; the faults the real firmware
//! decides for itself are refused there with the reason.
//!
//! `fault KIND[=VALUE]`, `clear`, `payload KG`, `tip-force NEWTONS`,
//! `metal CH FRACTION`, `disconnect SECONDS`, `status` (a JSON object).

use std::path::Path;

use super::bridge::Faults;
use super::faults_spec::FaultSpec;
use super::firmware::{FirmwareMock, refused_fault};
use super::pty::{Control, MockDevice, MockSnapshot};

/// The mock that runs: the emulated firmware, or the real one in simavr.
pub enum AnyMock {
    /// The emulated firmware ([`MockDevice`]).
    Emulated(MockDevice),
    /// The firmware's ELF in simavr ([`FirmwareMock`]).
    Firmware(FirmwareMock),
}

impl AnyMock {
    /// Sends a change to the running mock.
    pub fn control(&self, c: Control) {
        match self {
            AnyMock::Emulated(m) => m.control(c),
            AnyMock::Firmware(m) => m.control(c),
        }
    }

    /// The mock's latest state.
    pub fn snapshot(&mut self) -> MockSnapshot {
        match self {
            AnyMock::Emulated(m) => m.snapshot(),
            AnyMock::Firmware(m) => m.snapshot(),
        }
    }

    /// Path the host opens for the bridge.
    pub fn link_path(&self) -> &Path {
        match self {
            AnyMock::Emulated(m) => m.link_path(),
            AnyMock::Firmware(m) => m.link_path(),
        }
    }

    /// Path the host opens for the IMU.
    pub fn imu_path(&self) -> &Path {
        match self {
            AnyMock::Emulated(m) => m.imu_path(),
            AnyMock::Firmware(m) => m.imu_path(),
        }
    }

    /// Stops it.
    pub fn stop(&mut self) {
        match self {
            AnyMock::Emulated(m) => m.stop(),
            AnyMock::Firmware(m) => m.stop(),
        }
    }

    fn is_firmware(&self) -> bool {
        matches!(self, AnyMock::Firmware(_))
    }
}

/// A number the command line gave: present and finite.
fn number(w: Option<&str>) -> Result<f64, String> {
    let w = w.ok_or("missing value")?;
    let x: f64 = w.parse().map_err(|_| format!("{w:?} is not a number"))?;
    x.is_finite().then_some(x).ok_or_else(|| "value must be finite".to_string())
}

/// What one control line asks for, parsed and checked, before it is done.
#[derive(Debug, Clone, PartialEq)]
pub enum Command {
    /// `fault KIND[=VALUE]`: add a fault to those in force.
    Fault(FaultSpec),
    /// `clear`: no faults.
    Clear,
    /// `payload KG`.
    Payload(f64),
    /// `tip-force NEWTONS` (towards bellows 1).
    TipForce(f64),
    /// `metal CH FRACTION`.
    Metal(usize, f64),
    /// `disconnect SECONDS`.
    Disconnect(f64),
    /// `reset-bridge`: the bridge's MCU resets, as by a brown-out.
    ResetBridge,
    /// `reset-chip`: the LDC1614 resets to its defaults, asleep.
    ResetChip,
    /// `forget-stream`: the emulated bridge stops streaming without a word.
    ForgetStream,
    /// `air off|on`: the air supply.
    Air(bool),
    /// `power-cycle`: the board loses power and gets it back.
    PowerCycle,
    /// `status`.
    Status,
}

impl std::str::FromStr for Command {
    type Err = String;

    fn from_str(line: &str) -> Result<Command, String> {
        let mut words = line.split_whitespace();
        let cmd = match words.next() {
            Some("fault") => Command::Fault(words.next().ok_or("fault needs KIND[=VALUE]")?.parse()?),
            Some("clear") => Command::Clear,
            Some("payload") => {
                let kg = number(words.next())?;
                if kg < 0.0 {
                    return Err("payload must not be negative".into());
                }
                // The capture's bound: ten times the paper's heaviest payload.
                if kg > 50.0 {
                    return Err(format!("payload {kg} kg is above 50 kg, more than the joint can hold"));
                }
                Command::Payload(kg)
            }
            Some("tip-force") => {
                let n = number(words.next())?;
                if n.abs() > 1000.0 {
                    return Err(format!("tip-force {n} N is beyond ±1000 N"));
                }
                Command::TipForce(n)
            }
            Some("metal") => {
                let word = words.next().unwrap_or_default();
                // A channel is a whole number 0–3, not a float cast down (−1 → 0, 1.7 → 1).
                let ch = match word.parse::<usize>() {
                    Ok(c) if c <= 3 => c,
                    _ => return Err(format!("metal CH FRACTION: channel {word:?} must be 0, 1, 2 or 3")),
                };
                let x = number(words.next())?;
                if !(0.0..0.5).contains(&x) {
                    return Err("metal CH FRACTION needs a fraction in [0, 0.5)".into());
                }
                Command::Metal(ch, x)
            }
            Some("disconnect") => Command::Disconnect(number(words.next())?.max(0.0)),
            Some("status") => Command::Status,
            Some("reset-bridge") => Command::ResetBridge,
            Some("reset-chip") => Command::ResetChip,
            Some("forget-stream") => Command::ForgetStream,
            Some("air") => match words.next() {
                Some("on") => Command::Air(true),
                Some("off") => Command::Air(false),
                other => return Err(format!("air takes on or off, not {other:?}")),
            },
            Some("power-cycle") => Command::PowerCycle,
            Some(other) => {
                return Err(format!(
                    "unknown command {other:?} (fault, clear, payload, tip-force, metal, disconnect, reset-bridge, reset-chip, forget-stream, air, power-cycle, status)"
                ));
            }
            None => return Err("empty command".into()),
        };
        match words.next() {
            Some(extra) => Err(format!("unexpected {extra:?} after the command")),
            None => Ok(cmd),
        }
    }
}

/// The faults `faults` becomes after `cmd`, or why the mock refuses it.
pub fn next_faults(cmd: &Command, faults: &Faults, firmware: bool) -> Result<Faults, String> {
    let mut next = faults.clone();
    match cmd {
        Command::Fault(spec) => spec.apply(&mut next),
        Command::Clear => next = Faults::default(),
        Command::Metal(ch, x) => FaultSpec::Metal(*ch, *x).apply(&mut next),
        Command::Air(on) => next.air_off = !on,
        _ => return Ok(next),
    }
    if firmware && let Some(why) = refused_fault(&next) {
        return Err(why.into());
    }
    Ok(next)
}

/// Carries out one control line on `mock`, whose faults in force are
/// `faults`; the reply line (`ok`, or the status JSON), or the error.
pub fn handle(line: &str, mock: &mut AnyMock, faults: &mut Faults) -> Result<String, String> {
    let cmd: Command = line.parse()?;
    match cmd {
        Command::Fault(_) | Command::Clear | Command::Metal(..) | Command::Air(_) => {
            *faults = next_faults(&cmd, faults, mock.is_firmware())?;
            mock.control(Control::SetFaults(faults.clone()));
        }
        Command::Payload(kg) => mock.control(Control::SetPayloadKg(kg)),
        Command::TipForce(n) => mock.control(Control::SetTipForceN([n, 0.0, 0.0])),
        Command::Disconnect(s) => mock.control(Control::Disconnect(s)),
        Command::ResetBridge => mock.control(Control::ResetBridge),
        Command::ResetChip => mock.control(Control::ResetChip),
        Command::ForgetStream if mock.is_firmware() => {
            return Err("forget-stream is refused with --firmware: the firmware decides its own streaming".into());
        }
        Command::ForgetStream => mock.control(Control::ForgetStream),
        Command::PowerCycle => mock.control(Control::PowerCycle),
        Command::Status => return Ok(status_json(&mock.snapshot()).to_string()),
    }
    Ok("ok".into())
}

/// The `status` reply.
pub fn status_json(s: &MockSnapshot) -> serde_json::Value {
    serde_json::json!({
        "time_s": s.time_s,
        "host_connected": s.host_connected,
        "link_device": s.link_device,
        "samples_sent": s.counters.samples_sent,
        "overflows": s.counters.overflows,
        "mixed_passed": s.counters.mixed_passed,
        "mixed_flagged": s.counters.mixed_flagged,
        "clean_flagged": s.counters.clean_flagged,
        "rx_errors": s.counters.rx_errors,
        "frames_dropped": s.counters.frames_dropped,
        "outputs": s.outputs,
        "pressures_pa": s.pressures_pa,
        "watchdog_tripped": s.watchdog_tripped,
        "inductances_h": s.inductances_h,
        "reconnects": s.reconnects,
        "dac": s.dac.as_ref().map(|d| serde_json::json!({
            "input": d.input.map(|c| c.code),
            "eeprom": d.eeprom.map(|c| c.code),
            "vref": d.input.map(|c| if c.vref_internal { "internal" } else { "vdd" }),
            "gain": d.input.map(|c| if c.gain2 { 2 } else { 1 }),
            "pd": d.input.map(|c| c.pd),
            "output_v": (0..4).map(|ch| d.output_v(ch)).collect::<Vec<_>>(),
        })),
        "firmware": s.firmware.as_ref().map(|f| serde_json::json!({
            "sim_time_s": f.sim_time_s,
            "sets_sent": f.sets_sent,
            "mixed_sets": f.mixed_sets,
            "whole_sets": f.whole_sets,
            "stack_used_bytes": f.stack_used_bytes,
            "idle_permille": f.idle_permille,
            "idle_cycles_per_set": f.idle_cycles_per_set,
            "latency_max_us": f.latency_max_us,
            "latency_mean_us": f.latency_mean_us,
            "scl_falls": f.scl_falls,
            "register_read_us": f.register_read_us,
            "resets": f.resets,
            "harness_running": f.harness_running,
        })),
        "board": s.firmware.as_ref().map(|f| serde_json::json!({
            "opens": f.board.opens,
            "last_open_s": f.board.last_open_s,
            "resets": f.board.resets.iter().map(|r| serde_json::json!({"cause": r.cause, "sim_time_s": r.sim_time_s})).collect::<Vec<_>>(),
            "boot_loops": f.board.boot_loops,
            "bootloader_rx_bytes": f.board.bootloader_rx_bytes,
        })),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mock::MockOptions;

    #[test]
    fn commands_parse_and_nonsense_is_refused_with_the_reason() {
        assert_eq!("metal 2 0.1".parse(), Ok(Command::Metal(2, 0.1)));
        assert_eq!("payload 9".parse(), Ok(Command::Payload(9.0)));
        assert_eq!("disconnect -3".parse(), Ok(Command::Disconnect(0.0)));
        assert_eq!("fault i2c-stuck".parse(), Ok(Command::Fault(FaultSpec::I2cStuck)));
        assert_eq!("status".parse(), Ok(Command::Status));
        for bad in ["metal -1 0.1", "metal 1.7 0.1", "metal 4 0.1", "metal x 0.1"] {
            let e = bad.parse::<Command>().expect_err(bad);
            assert!(e.contains("must be 0, 1, 2 or 3"), "{bad}: {e}");
        }
        for (bad, says) in [
            ("metal 1 0.7", "fraction"),
            ("payload -1", "negative"),
            ("payload nan", "finite"),
            ("payload 1e308", "above 50 kg"),
            ("tip-force", "missing"),
            ("tip-force 1e300", "1000 N"),
            ("fault gremlins", "unknown fault"),
            ("status now", "unexpected"),
            ("fly", "unknown command"),
            ("", "empty"),
        ] {
            let e = bad.parse::<Command>().expect_err(bad);
            assert!(e.contains(says), "{bad}: {e}");
        }
    }

    #[test]
    fn metal_and_flaky_are_faults_like_any_other_and_clear_ends_them() {
        let f = next_faults(&"fault metal=1:0.02".parse().expect("parses"), &Faults::default(), false).expect("ok");
        let f = next_faults(&Command::Metal(3, 0.01), &f, false).expect("ok");
        let f = next_faults(&"fault flaky=4".parse().expect("parses"), &f, false).expect("ok");
        assert_eq!((f.metal_bias, f.flaky_period_s), ([0.0, 0.02, 0.0, 0.01], Some(4.0)));
        assert_eq!(next_faults(&Command::Clear, &f, false).expect("ok"), Faults::default());
        // The real firmware refuses what it decides for itself, and says why.
        for k in ["slow-read=500", "stall", "corrupt=0.1", "flaky=4"] {
            let e = next_faults(&format!("fault {k}").parse().expect("parses"), &Faults::default(), true).expect_err(k);
            assert!(e.contains("refused with --firmware"), "{k}: {e}");
        }
        assert!(next_faults(&"fault i2c-silent".parse().expect("parses"), &Faults::default(), true).is_ok());
    }

    #[test]
    fn the_emulated_mock_takes_commands_and_reports_status() {
        let mut mock = AnyMock::Emulated(MockDevice::spawn(MockOptions::default()).expect("a mock"));
        let mut faults = Faults::default();
        assert_eq!(handle("metal 2 0.1", &mut mock, &mut faults), Ok("ok".into()));
        assert_eq!(faults.metal_bias[2], 0.1);
        assert!(handle("metal 1.5 0.1", &mut mock, &mut faults).is_err());
        let status: serde_json::Value = serde_json::from_str(&handle("status", &mut mock, &mut faults).expect("status")).expect("json");
        assert!(status["firmware"].is_null() && status["outputs"].is_array(), "{status}");
        mock.stop();
    }
}
