//! Fault specifications as users write them: `KIND[=VALUE]`, on the
//! `bellows-mock` command line and over its control socket.

use super::bridge::Faults;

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
            other => {
                return Err(format!(
                    "unknown fault {other:?} (corrupt=RATE, drop=RATE, stall, drift=PPM, broken-coil=CH, over-range=CH, metal=CH[:FRACTION], flaky=SECONDS, slow-read=MICROSECONDS, amplitude=CH, i2c-silent, i2c-stuck, no-clkin, dac-swap=CH,CH)"
                ));
            }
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
