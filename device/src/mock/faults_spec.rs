//! Fault specifications as users write them: `KIND[=VALUE]`, on the
//! `bellows-mock` command line and over its control socket.
//!
//! [`FAULT_KINDS`] is the one list of them: parsing refuses a kind it does
//! not hold, and the unknown-fault message, `bellows-mock --help` and
//! docs/simulator.md's list are made from it (a test holds the doc to it).

use super::bridge::Faults;

/// One kind of fault, as the list of them shows it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FaultKind {
    /// What the user writes before any `=`.
    pub name: &'static str,
    /// The value's form after `=`, if the kind takes one.
    pub value: Option<&'static str>,
    /// What it does, in a few words.
    pub help: &'static str,
    /// A value that parses, for the list's own test.
    pub example: Option<&'static str>,
}

impl FaultKind {
    /// `name` or `name=VALUE`.
    pub fn usage(&self) -> String {
        match self.value {
            Some(v) => format!("{}={v}", self.name),
            None => self.name.to_string(),
        }
    }
}

/// Every fault the mock can inject.
pub const FAULT_KINDS: &[FaultKind] = &[
    FaultKind {
        name: "corrupt",
        value: Some("RATE"),
        help: "each byte to the host is bit-flipped with this probability",
        example: Some("0.01"),
    },
    FaultKind { name: "drop", value: Some("RATE"), help: "each frame to the host is dropped with this probability", example: Some("0.01") },
    FaultKind { name: "stall", value: None, help: "the firmware hangs: no replies, no samples, outputs frozen", example: None },
    FaultKind { name: "drift", value: Some("PPM"), help: "the bridge crystal runs fast (or slow, negative)", example: Some("-150") },
    FaultKind {
        name: "broken-coil",
        value: Some("CH"),
        help: "that coil's tank does not oscillate: code 0, amplitude and zero-count errors (rejected)",
        example: Some("2"),
    },
    FaultKind {
        name: "over-range",
        value: Some("CH"),
        help: "that channel's frequency is driven above f_REF: ERR_OR (rejected)",
        example: Some("1"),
    },
    FaultKind {
        name: "metal",
        value: Some("CH[:FRACTION]"),
        help: "that channel's inductance drops by the fraction (0.005 unless given)",
        example: Some("1:0.02"),
    },
    FaultKind {
        name: "flaky",
        value: Some("SECONDS"),
        help: "the pty is closed and recreated (a new device node behind the same link) for 1 s every SECONDS",
        example: Some("5"),
    },
    FaultKind {
        name: "slow-read",
        value: Some("MICROSECONDS"),
        help: "the bridge waits this long after each data-ready edge before it reads; beyond a dwell its samples are mixed and flagged `set_uncertain`",
        example: Some("800"),
    },
    FaultKind {
        name: "amplitude",
        value: Some("CH"),
        help: "that tank's R_P is halved: an amplitude warning, the data valid and used",
        example: Some("0"),
    },
    FaultKind {
        name: "i2c-silent",
        value: None,
        help: "no device on the I²C bus answers its address (unpowered, unplugged)",
        example: None,
    },
    FaultKind { name: "i2c-stuck", value: None, help: "a device holds SDA low until the bridge recovers the bus, once", example: None },
    FaultKind {
        name: "no-clkin",
        value: None,
        help: "no clock on the LDC1614's CLKIN: a chip configured for it converts nothing",
        example: None,
    },
    FaultKind { name: "dac-swap", value: Some("CH,CH"), help: "two DAC channels wired to each other's regulator", example: Some("0,2") },
];

/// The kinds as one line: `corrupt=RATE, drop=RATE, stall, …`.
pub fn fault_kinds_line() -> String {
    FAULT_KINDS.iter().map(FaultKind::usage).collect::<Vec<_>>().join(", ")
}

/// The `--fault` flag's help.
pub fn fault_help() -> String {
    let mut s = String::from("Fault to inject from the start (repeatable):\n");
    for k in FAULT_KINDS {
        s.push_str(&format!("  {:<28} {}\n", k.usage(), k.help));
    }
    s
}

/// The kinds as the docs list them: one Markdown item each.
pub fn fault_kinds_markdown() -> String {
    FAULT_KINDS.iter().map(|k| format!("- `{}`: {}.\n", k.usage(), k.help)).collect()
}

/// A parsed `--fault` argument.
#[derive(Debug, Clone, PartialEq)]
pub enum FaultSpec {
    /// `corrupt=RATE`: each byte to the host flipped with this probability.
    Corrupt(f64),
    /// `drop=RATE`: each frame to the host dropped with this probability.
    Drop(f64),
    /// `stall`: the bridge stops answering and streaming.
    Stall,
    /// `drift=PPM`: the bridge crystal runs fast (or slow, negative).
    Drift(f64),
    /// `broken-coil=CH`: the coil on channel CH is broken (amplitude error).
    BrokenCoil(usize),
    /// `over-range=CH`: channel CH over-ranges.
    OverRange(usize),
    /// `metal=CH[:FRACTION]`: metal near the bellows of channel CH lowers its inductance.
    Metal(usize, f64),
    /// `flaky=SECONDS`: the link drops for one second every SECONDS.
    Flaky(f64),
    /// `slow-read=MICROSECONDS`: the bridge waits this long after data-ready before it reads.
    SlowRead(f64),
    /// `amplitude=CH`: an amplitude warning on channel CH (its RP halved), with valid data.
    Amplitude(usize),
    /// `i2c-silent`: no device on the I²C bus answers its address (unpowered, unplugged).
    I2cSilent,
    /// `i2c-stuck`: a device holds SDA low until the master clocks it out (one recovery).
    I2cStuck,
    /// `no-clkin`: no clock on the LDC1614's CLKIN pin.
    NoClkin,
    /// `dac-swap=CH,CH`: two DAC channels wired to each other's regulator.
    DacSwap(usize, usize),
}

fn channel(v: &str) -> Result<usize, String> {
    let ch: usize = v.parse().map_err(|_| format!("{v:?} is not a channel number"))?;
    if ch > 3 {
        return Err(format!("channel {ch} does not exist (0–3)"));
    }
    Ok(ch)
}

fn number(kind: &str, v: Option<&str>) -> Result<f64, String> {
    let v = v.ok_or_else(|| format!("fault {kind} needs a value ({kind}=VALUE)"))?;
    let x: f64 = v.parse().map_err(|_| format!("{v:?} is not a number"))?;
    if !x.is_finite() {
        return Err(format!("{kind} value must be finite"));
    }
    Ok(x)
}

fn rate(kind: &str, v: Option<&str>) -> Result<f64, String> {
    let x = number(kind, v)?;
    if !(0.0..=1.0).contains(&x) {
        return Err(format!("{kind} rate {x} must be between 0 and 1"));
    }
    Ok(x)
}

impl std::str::FromStr for FaultSpec {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        let (kind, value) = match s.split_once('=') {
            Some((k, v)) => (k.trim(), Some(v.trim())),
            None => (s.trim(), None),
        };
        if !FAULT_KINDS.iter().any(|k| k.name == kind) {
            return Err(format!("unknown fault {kind:?} ({})", fault_kinds_line()));
        }
        Ok(match kind {
            "corrupt" => FaultSpec::Corrupt(rate(kind, value)?),
            "drop" => FaultSpec::Drop(rate(kind, value)?),
            "stall" => FaultSpec::Stall,
            "drift" => FaultSpec::Drift(number(kind, value)?),
            "broken-coil" => FaultSpec::BrokenCoil(channel(value.ok_or("broken-coil needs a channel")?)?),
            "over-range" => FaultSpec::OverRange(channel(value.ok_or("over-range needs a channel")?)?),
            "metal" => {
                let v = value.ok_or("metal needs a channel")?;
                let (ch, frac) = match v.split_once(':') {
                    Some((c, f)) => (channel(c)?, number("metal", Some(f))?),
                    None => (channel(v)?, 0.005),
                };
                if !(0.0..0.5).contains(&frac) {
                    return Err(format!("metal fraction {frac} must be in [0, 0.5)"));
                }
                FaultSpec::Metal(ch, frac)
            }
            "slow-read" => {
                let us = number(kind, value)?;
                if !(0.0..=1e6).contains(&us) {
                    return Err(format!("slow-read {us} µs must be between 0 and 1 000 000"));
                }
                FaultSpec::SlowRead(us)
            }
            "amplitude" => FaultSpec::Amplitude(channel(value.ok_or("amplitude needs a channel")?)?),
            "i2c-silent" => FaultSpec::I2cSilent,
            "i2c-stuck" => FaultSpec::I2cStuck,
            "no-clkin" => FaultSpec::NoClkin,
            "dac-swap" => {
                let v = value.ok_or("dac-swap needs two channels, dac-swap=CH,CH")?;
                let (a, b) = v.split_once(',').ok_or("dac-swap needs two channels, dac-swap=CH,CH")?;
                let (a, b) = (channel(a.trim())?, channel(b.trim())?);
                if a == b {
                    return Err(format!("dac-swap={a},{b} swaps a channel with itself"));
                }
                FaultSpec::DacSwap(a, b)
            }
            "flaky" => {
                let p = number(kind, value)?;
                if p <= 1.0 {
                    return Err("flaky period must exceed the 1 s outage".into());
                }
                FaultSpec::Flaky(p)
            }
            other => return Err(format!("fault {other:?} is listed but not parsed: a bellows-mock bug")),
        })
    }
}

impl FaultSpec {
    /// Applies the fault to `faults`; every kind is a field of [`Faults`].
    pub fn apply(&self, faults: &mut Faults) {
        match *self {
            FaultSpec::Corrupt(r) => faults.corrupt_rate = r,
            FaultSpec::Drop(r) => faults.drop_rate = r,
            FaultSpec::Stall => faults.stalled = true,
            FaultSpec::Drift(p) => faults.clock_drift_ppm = p,
            FaultSpec::BrokenCoil(c) => faults.broken_coil = Some(c),
            FaultSpec::OverRange(c) => faults.over_range = Some(c),
            FaultSpec::SlowRead(us) => faults.slow_read_s = us * 1e-6,
            FaultSpec::Amplitude(c) => faults.amplitude = Some(c),
            FaultSpec::I2cSilent => faults.i2c_silent = true,
            FaultSpec::I2cStuck => faults.i2c_stuck = true,
            FaultSpec::NoClkin => faults.no_clkin = true,
            FaultSpec::DacSwap(a, b) => faults.dac_swap = Some((a, b)),
            FaultSpec::Metal(ch, x) => faults.metal_bias[ch] = x,
            FaultSpec::Flaky(p) => faults.flaky_period_s = Some(p),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_listed_kind_parses_and_nothing_else_does() {
        for k in FAULT_KINDS {
            let spec = match k.example {
                Some(v) => format!("{}={v}", k.name),
                None => k.name.to_string(),
            };
            assert!(spec.parse::<FaultSpec>().is_ok(), "{spec}: {:?}", spec.parse::<FaultSpec>());
        }
        let e = "warp=9".parse::<FaultSpec>().expect_err("not a fault");
        assert!(e.contains(&fault_kinds_line()), "{e}");
        assert!(fault_help().contains("i2c-stuck") && fault_help().contains("dac-swap=CH,CH"));
    }

    #[test]
    fn the_docs_list_every_kind() {
        let doc = include_str!("../../../docs/simulator.md");
        let list = fault_kinds_markdown();
        assert!(doc.contains(&list), "docs/simulator.md's fault list must be, verbatim:\n{list}");
    }

    #[test]
    fn parses_every_kind_and_refuses_nonsense() {
        assert_eq!("corrupt=0.01".parse(), Ok(FaultSpec::Corrupt(0.01)));
        assert_eq!("stall".parse(), Ok(FaultSpec::Stall));
        assert_eq!("drift=-150".parse(), Ok(FaultSpec::Drift(-150.0)));
        assert_eq!("broken-coil=2".parse(), Ok(FaultSpec::BrokenCoil(2)));
        assert_eq!("metal=1".parse(), Ok(FaultSpec::Metal(1, 0.005)));
        assert_eq!("metal=1:0.02".parse(), Ok(FaultSpec::Metal(1, 0.02)));
        assert_eq!("flaky=5".parse(), Ok(FaultSpec::Flaky(5.0)));
        assert_eq!("slow-read=750".parse(), Ok(FaultSpec::SlowRead(750.0)));
        assert_eq!("amplitude=3".parse(), Ok(FaultSpec::Amplitude(3)));
        assert_eq!("i2c-silent".parse(), Ok(FaultSpec::I2cSilent));
        assert_eq!("i2c-stuck".parse(), Ok(FaultSpec::I2cStuck));
        assert_eq!("no-clkin".parse(), Ok(FaultSpec::NoClkin));
        assert_eq!("dac-swap=0,2".parse(), Ok(FaultSpec::DacSwap(0, 2)));
        for bad in ["dac-swap=1,1", "dac-swap=0", "dac-swap=0,4"] {
            assert!(bad.parse::<FaultSpec>().is_err(), "{bad}");
        }
        assert!("slow-read=-1".parse::<FaultSpec>().is_err());
        assert!("amplitude=4".parse::<FaultSpec>().is_err());
        let mut f = Faults::default();
        FaultSpec::SlowRead(750.0).apply(&mut f);
        FaultSpec::Amplitude(3).apply(&mut f);
        assert!((f.slow_read_s - 750e-6).abs() < 1e-12 && f.amplitude == Some(3));
        for bad in ["corrupt=2", "drop", "broken-coil=7", "metal=0:0.9", "flaky=0.5", "drift=nan", "gremlins"] {
            assert!(bad.parse::<FaultSpec>().is_err(), "{bad}");
        }
        let mut f = Faults::default();
        FaultSpec::BrokenCoil(1).apply(&mut f);
        assert_eq!(f.broken_coil, Some(1));
        FaultSpec::Metal(2, 0.02).apply(&mut f);
        FaultSpec::Flaky(5.0).apply(&mut f);
        assert_eq!((f.metal_bias, f.flaky_period_s), ([0.0, 0.0, 0.02, 0.0], Some(5.0)));
    }
}
