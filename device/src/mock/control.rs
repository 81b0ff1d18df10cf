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

fn finite(w: &str) -> Result<f64, String> {
    let x: f64 = w.parse().map_err(|_| format!("{w:?} is not a number"))?;
    x.is_finite().then_some(x).ok_or_else(|| "value must be finite".to_string())
}

fn payload_kg(w: &str) -> Result<f64, String> {
    let kg = finite(w)?;
    if kg < 0.0 {
        return Err("payload must not be negative".into());
    }
    // The capture's bound: ten times the paper's heaviest payload.
    if kg > 50.0 {
        return Err(format!("payload {kg} kg is above 50 kg, more than the joint can hold"));
    }
    Ok(kg)
}

fn tip_force_n(w: &str) -> Result<f64, String> {
    let n = finite(w)?;
    if n.abs() > 1000.0 {
        return Err(format!("tip-force {n} N is beyond ±1000 N"));
    }
    Ok(n)
}

fn metal_channel(w: &str) -> Result<usize, String> {
    // A channel is a whole number 0–3, not a float cast down (−1 → 0, 1.7 → 1).
    match w.parse::<usize>() {
        Ok(c) if c <= 3 => Ok(c),
        _ => Err(format!("channel {w:?} must be 0, 1, 2 or 3")),
    }
}

fn metal_fraction(w: &str) -> Result<f64, String> {
    let x = finite(w)?;
    if !(0.0..0.5).contains(&x) {
        return Err("metal CH FRACTION needs a fraction in [0, 0.5)".into());
    }
    Ok(x)
}

fn seconds(w: &str) -> Result<f64, String> {
    Ok(finite(w)?.max(0.0))
}

fn air(w: &str) -> Result<bool, String> {
    match w {
        "on" => Ok(true),
        "off" => Ok(false),
        other => Err(format!("air takes on or off, not {other:?}")),
    }
}

/// What one control line asks for, parsed and checked, before it is done.
/// Parsed by clap (`help` lists the commands), one line a command.
#[derive(Debug, Clone, PartialEq, clap::Subcommand)]
pub enum Command {
    /// Add a fault to those in force (the kinds: bellows-mock --help).
    Fault {
        /// KIND[=VALUE]
        #[arg(value_parser = |s: &str| s.parse::<FaultSpec>())]
        spec: FaultSpec,
    },
    /// No faults.
    Clear,
    /// The payload at the end of the arm, kg.
    Payload {
        /// KG
        #[arg(value_parser = payload_kg, allow_negative_numbers = true)]
        kg: f64,
    },
    /// A lateral force at the distal plate towards bellows 1, newtons.
    TipForce {
        /// NEWTONS
        #[arg(value_parser = tip_force_n, allow_negative_numbers = true)]
        newtons: f64,
    },
    /// Metal near channel CH's bellows lowers its inductance by FRACTION.
    Metal {
        /// CH (0–3)
        #[arg(value_parser = metal_channel, allow_negative_numbers = true)]
        channel: usize,
        /// FRACTION, in [0, 0.5)
        #[arg(value_parser = metal_fraction, allow_negative_numbers = true)]
        fraction: f64,
    },
    /// The bridge's port goes away for SECONDS and comes back.
    Disconnect {
        /// SECONDS
        #[arg(value_parser = seconds, allow_negative_numbers = true)]
        seconds: f64,
    },
    /// The bridge's MCU resets, as by a brown-out.
    ResetBridge,
    /// The LDC1614 resets to its defaults, asleep.
    ResetChip,
    /// The emulated bridge stops streaming without a word.
    ForgetStream,
    /// The air supply, on or off.
    Air {
        /// on|off
        #[arg(value_parser = air, action = clap::ArgAction::Set)]
        on: bool,
    },
    /// The board loses power and gets it back.
    PowerCycle,
    /// Every field of the mock's state, as one JSON line.
    Status,
}

/// One control line.
#[derive(Debug, clap::Parser)]
#[command(no_binary_name = true, name = "bellows-mock control", disable_help_flag = true, help_template = "{subcommands}")]
struct Line {
    #[command(subcommand)]
    command: Command,
}

impl std::str::FromStr for Command {
    type Err = String;

    fn from_str(line: &str) -> Result<Command, String> {
        use clap::Parser;
        let words: Vec<&str> = line.split_whitespace().collect();
        if words.is_empty() {
            return Err("empty command (help lists them)".into());
        }
        match Line::try_parse_from(&words) {
            Ok(l) => Ok(l.command),
            // The reply is one line: clap's lines, joined, without its
            // "error: " (the reply adds its own).
            Err(e) => {
                let text = e.render().to_string();
                let lines: Vec<String> = text
                    .lines()
                    .map(|l| l.split_whitespace().collect::<Vec<_>>().join(" "))
                    .filter(|l| !l.is_empty() && !l.starts_with("For more information"))
                    .collect();
                Err(lines.join("; ").trim_start_matches("error: ").to_string())
            }
        }
    }
}

/// The faults `faults` becomes after `cmd`, or why the mock refuses it.
pub fn next_faults(cmd: &Command, faults: &Faults, firmware: bool) -> Result<Faults, String> {
    let mut next = faults.clone();
    match cmd {
        Command::Fault { spec } => spec.apply(&mut next),
        Command::Clear => next = Faults::default(),
        Command::Metal { channel, fraction } => FaultSpec::Metal(*channel, *fraction).apply(&mut next),
        Command::Air { on } => next.air_off = !on,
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
    let cmd: Command = match line.parse() {
        Ok(c) => c,
        // `help` is answered, not refused.
        Err(text) if line.split_whitespace().next() == Some("help") => return Ok(text),
        Err(e) => return Err(e),
    };
    match cmd {
        Command::Fault { .. } | Command::Clear | Command::Metal { .. } | Command::Air { .. } => {
            *faults = next_faults(&cmd, faults, mock.is_firmware())?;
            mock.control(Control::SetFaults(faults.clone()));
        }
        Command::Payload { kg } => mock.control(Control::SetPayloadKg(kg)),
        Command::TipForce { newtons } => mock.control(Control::SetTipForceN([newtons, 0.0, 0.0])),
        Command::Disconnect { seconds } => mock.control(Control::Disconnect(seconds)),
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

/// The `status` reply: the snapshot, every field of it.
pub fn status_json(s: &MockSnapshot) -> serde_json::Value {
    // A snapshot is plain data (numbers, strings, arrays): it always serialises.
    serde_json::to_value(s).unwrap_or_default()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mock::MockOptions;

    #[test]
    fn commands_parse_and_nonsense_is_refused_with_the_reason() {
        assert_eq!("metal 2 0.1".parse(), Ok(Command::Metal { channel: 2, fraction: 0.1 }));
        assert_eq!("payload 9".parse(), Ok(Command::Payload { kg: 9.0 }));
        assert_eq!("disconnect -3".parse(), Ok(Command::Disconnect { seconds: 0.0 }));
        assert_eq!("fault i2c-stuck".parse(), Ok(Command::Fault { spec: FaultSpec::I2cStuck }));
        assert_eq!("air off".parse(), Ok(Command::Air { on: false }));
        assert_eq!("status".parse(), Ok(Command::Status));
        // help lists every command, on one line.
        let help = "help".parse::<Command>().expect_err("help is a reply, not a command");
        assert!(!help.contains('\n') && help.contains("reset-bridge") && help.contains("power-cycle"), "{help}");
        for bad in ["metal -1 0.1", "metal 1.7 0.1", "metal 4 0.1", "metal x 0.1"] {
            let e = bad.parse::<Command>().expect_err(bad);
            assert!(e.contains("must be 0, 1, 2 or 3"), "{bad}: {e}");
        }
        for (bad, says) in [
            ("metal 1 0.7", "fraction"),
            ("payload -1", "negative"),
            ("payload nan", "finite"),
            ("payload 1e308", "above 50 kg"),
            ("tip-force", "required"),
            ("tip-force 1e300", "1000 N"),
            ("fault gremlins", "unknown fault"),
            ("status now", "unexpected argument"),
            ("fly", "unrecognized subcommand"),
            ("", "empty"),
        ] {
            let e = bad.parse::<Command>().expect_err(bad);
            assert!(e.contains(says), "{bad}: {e}");
        }
    }

    #[test]
    fn metal_and_flaky_are_faults_like_any_other_and_clear_ends_them() {
        let f = next_faults(&"fault metal=1:0.02".parse().expect("parses"), &Faults::default(), false).expect("ok");
        let f = next_faults(&Command::Metal { channel: 3, fraction: 0.01 }, &f, false).expect("ok");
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
        // Every field of the snapshot, the counters at the top level.
        for key in ["imu_device", "bytes_dropped", "idrive", "auto_amplitude_wakes", "samples_sent", "mixed_passed", "time_s"] {
            assert!(!status[key].is_null(), "{key} in {status}");
        }
        mock.stop();
    }
}
