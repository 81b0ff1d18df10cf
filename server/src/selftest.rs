//! A bridge board checked part by part, for the first bench session with a
//! new board (docs/firmware.md, "Bringing a new board up").
//!
//! Each check names what it found in words a person at the bench acts on:
//! which address answered instead of the configured one, which clock is
//! missing, which DAC channel drives which bellows. A check that cannot run
//! (no air, no monitors wired) is skipped with its reason, never passed
//! silently. The self-test holds the control lease for its whole length, so
//! nothing else commands the joint while it puts pressure on one bellows at a
//! time.

use std::time::Duration;

use bellows_device::dac::DacReadback;
use bellows_device::ldc1614::registers as reg;
use bellows_device::protocol::StatusScope;
use tracing::info;

use crate::error::ServerError;
use crate::joint::JointRuntime;
use crate::joint::drive::LeaseGuard;

/// One check's outcome.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Check {
    /// Its name: `bus_scan`, `ldc_identity`, `ldc_registers`, `data_ready`,
    /// `channels`, `dac_state`, `dac_loopback`, `twi_speed`, `intb`.
    pub name: &'static str,
    /// Passed, or skipped.
    pub ok: bool,
    /// Not run; `detail` says why.
    pub skipped: bool,
    /// What was found.
    pub detail: String,
}

impl Check {
    fn pass(name: &'static str, detail: impl Into<String>) -> Check {
        Check { name, ok: true, skipped: false, detail: detail.into() }
    }
    fn fail(name: &'static str, detail: impl Into<String>) -> Check {
        Check { name, ok: false, skipped: false, detail: detail.into() }
    }
    fn skip(name: &'static str, detail: impl Into<String>) -> Check {
        Check { name, ok: true, skipped: true, detail: detail.into() }
    }
    fn of(name: &'static str, ok: bool, detail: impl Into<String>) -> Check {
        if ok { Check::pass(name, detail) } else { Check::fail(name, detail) }
    }
}

/// The pressure `dac_loopback` puts on one bellows at a time, Pa.
pub const LOOPBACK_PA: f64 = 20e3;

/// A register read is 48 bit times: S, the address, the pointer, Sr, the
/// address, two data bytes (five bytes of nine bits) and P.
pub const REGISTER_READ_BIT_TIMES: f64 = 48.0;

/// Runs every check on joint `j` for `by`; `air_on_ok` allows `dac_loopback`.
pub async fn run(j: &JointRuntime, by: &str, air_on_ok: bool) -> Result<Vec<Check>, ServerError> {
    let name = j.config().name.clone();
    let lease = j.control().acquire(&name, &format!("self-test by {by}"))?;
    let _guard = LeaseGuard { j, session: lease.session };
    info!(joint = %name, by, air_on_ok, "self-test");
    let link = j.link();
    let mut checks = Vec::new();
    checks.push(bus_scan(j).await);
    checks.push(ldc_identity(j).await);
    checks.push(ldc_registers(j).await);
    let (data_ready, scope_window) = data_ready(j).await;
    checks.push(data_ready);
    checks.push(channels(j));
    checks.push(match link.read_dac().await {
        Ok(d) => dac_state(&d),
        Err(e) => Check::fail("dac_state", format!("the DAC could not be read: {e}")),
    });
    checks.push(dac_loopback(j, air_on_ok, &lease.cancel).await);
    checks.push(twi_speed(link.scope(), &link.ldc_config()));
    checks.push(intb(scope_window));
    Ok(checks)
}

async fn bus_scan(j: &JointRuntime) -> Check {
    let want = j.config().i2c_address;
    let scan = match j.link().scan_bus().await {
        Ok(s) => s,
        Err(e) => return Check::fail("bus_scan", format!("the bridge could not scan its bus: {e}")),
    };
    let other = if want == reg::I2C_ADDRESS_LOW { reg::I2C_ADDRESS_HIGH } else { reg::I2C_ADDRESS_LOW };
    let at = |a: u8| if a == reg::I2C_ADDRESS_LOW { scan.ldc_0x2a } else { scan.ldc_0x2b };
    let seen = format!(
        "0x2A {}, 0x2B {}, DAC at {:#04x} {}",
        if scan.ldc_0x2a { "answers" } else { "silent" },
        if scan.ldc_0x2b { "answers" } else { "silent" },
        scan.dac_address,
        if scan.dac { "answers" } else { "silent" }
    );
    if !scan.ldc_0x2a && !scan.ldc_0x2b && !scan.dac {
        return Check::fail(
            "bus_scan",
            format!(
                "no device answers on the I²C bus ({seen}): check SDA and SCL through the level shifter, the pull-ups, and that the LDC1614 and the DAC are powered"
            ),
        );
    }
    if !at(want) && at(other) {
        return Check::fail(
            "bus_scan",
            format!(
                "the LDC1614 answers at {other:#04x}, not at the configured {want:#04x} ({seen}): its ADDR pin is tied {}; set [joints.ldc] i2c_address = {other:#04x}, or tie ADDR {}",
                if other == reg::I2C_ADDRESS_HIGH { "high" } else { "low" },
                if want == reg::I2C_ADDRESS_HIGH { "high" } else { "to GND" }
            ),
        );
    }
    if !at(want) {
        return Check::fail(
            "bus_scan",
            format!("no LDC1614 answers at {want:#04x} ({seen}): check its 3.3 V supply, SD (must be low) and its I²C wiring"),
        );
    }
    if !scan.dac {
        return Check::fail(
            "bus_scan",
            format!(
                "the DAC does not answer at {:#04x} ({seen}): check its wiring and supply (a part programmed to another address needs DAC_ADDRESS in firmware/bridge/config.h)",
                scan.dac_address
            ),
        );
    }
    Check::pass("bus_scan", seen)
}

async fn ldc_identity(j: &JointRuntime) -> Check {
    let link = j.link();
    match (link.read_register(reg::MANUFACTURER_ID).await, link.read_register(reg::DEVICE_ID).await) {
        (Ok(m), Ok(d)) if m == reg::TI_MANUFACTURER_ID && d == reg::LDC1614_DEVICE_ID => {
            Check::pass("ldc_identity", format!("MANUFACTURER_ID {m:#06x} (TI), DEVICE_ID {d:#06x} (LDC1612/LDC1614)"))
        }
        (Ok(m), Ok(d)) => Check::fail(
            "ldc_identity",
            format!("MANUFACTURER_ID {m:#06x}, DEVICE_ID {d:#06x}: not an LDC1614 (0x5449, 0x3055); another part answers at its address"),
        ),
        (Err(e), _) | (_, Err(e)) => Check::fail("ldc_identity", format!("the identity registers could not be read: {e}")),
    }
}

async fn ldc_registers(j: &JointRuntime) -> Check {
    let link = j.link();
    let cfg = link.ldc_config();
    let writes = match cfg.register_writes() {
        Ok(w) => w,
        Err(e) => return Check::fail("ldc_registers", format!("the configuration in force is invalid: {e}")),
    };
    let mut wrong = Vec::new();
    for (addr, want) in &writes {
        match link.read_register(*addr).await {
            Ok(got) if got & reg::written_bits(*addr) == *want & reg::written_bits(*addr) => {}
            Ok(got) => wrong.push(format!("{} ({addr:#04x}) reads {got:#06x}, configured {want:#06x}", reg::name(*addr).unwrap_or("?"))),
            Err(e) => return Check::fail("ldc_registers", format!("register {addr:#04x} could not be read: {e}")),
        }
    }
    if wrong.is_empty() {
        Check::pass("ldc_registers", format!("all {} configured registers read back as written", writes.len()))
    } else {
        Check::fail(
            "ldc_registers",
            format!(
                "{}: the chip was reset or never configured since (a supply sag resets it; bellows device reconnect writes it again)",
                wrong.join("; ")
            ),
        )
    }
}

/// Samples and INTB over one window: whether sets come, and the two scope
/// readings that bracket it for `intb`.
async fn data_ready(j: &JointRuntime) -> (Check, Option<(StatusScope, StatusScope)>) {
    let link = j.link();
    let period = link.ldc_config().set_period_s();
    // Long enough for two status frames (100 ms apart) and many sets; the
    // firmware itself says NO_DATA_READY after two set periods without an edge.
    let window = Duration::from_secs_f64((200.0 * period).clamp(0.3, 2.0));
    let c0 = link.counters();
    let s0 = next_scope(j, Duration::from_millis(500)).await;
    j.clock().sleep(window).await;
    let s1 = next_scope(j, Duration::from_millis(500)).await;
    let c1 = link.counters();
    let sets = c1.samples - c0.samples;
    let expected = window.as_secs_f64() / period;
    let scope = s0.zip(s1);
    let check = if sets == 0 {
        let edges = scope.map_or(0, |(a, b)| b.int0_edges.wrapping_sub(a.int0_edges));
        let why = if edges > 0 {
            format!("INTB fell {edges} times but no set was read: check the I²C bus")
        } else if c1.chip_reconfigures > c0.chip_reconfigures || link.ldc_config().clock.is_external() {
            "no data-ready edge: the LDC1614 converts nothing. It is configured for CLKIN: check the 40 MHz oscillator and its 3.3 V supply (or set [joints.ldc] clock = \"internal\"), and INTB's wiring to D2".to_string()
        } else {
            "no data-ready edge: the LDC1614 converts nothing (asleep, or INTB not wired to D2)".to_string()
        };
        Check::fail("data_ready", why)
    } else {
        Check::of(
            "data_ready",
            sets as f64 >= 0.5 * expected,
            format!(
                "{sets} sets in {:.0} ms, {:.0} expected at the configured {:.1} sets/s",
                window.as_secs_f64() * 1e3,
                expected,
                1.0 / period
            ),
        )
    };
    (check, scope)
}

/// The scope fields of the next status frame, within `limit`.
async fn next_scope(j: &JointRuntime, limit: Duration) -> Option<StatusScope> {
    let before = j.link().scope();
    let clock = j.clock();
    let deadline = clock.now() + limit;
    while clock.now() < deadline {
        let now = j.link().scope();
        if now.is_some() && now != before {
            return now;
        }
        clock.sleep(Duration::from_millis(10)).await;
    }
    j.link().scope()
}

fn channels(j: &JointRuntime) -> Check {
    let Some(s) = *j.link().latest().borrow() else {
        return Check::fail("channels", "no sample to judge: see data_ready");
    };
    let cfg = j.config();
    let expected: Vec<Option<f64>> = match bellows_model::design::design(&cfg.geometry, 0.0, None) {
        Ok(d) => cfg.tank_capacitance_f.iter().map(|c| Some(1.0 / (std::f64::consts::TAU * (d.inductance_h * c).sqrt()))).collect(),
        Err(_) => vec![None; 4],
    };
    let mut bad = Vec::new();
    let mut seen = Vec::new();
    for (ch, reading) in s.channels.iter().enumerate() {
        let f = reading.frequency_hz;
        seen.push(format!("{ch}: {}", f.map_or("—".into(), |f| format!("{:.3} MHz", f * 1e-6))));
        if reading.quality.rejects() {
            bad.push(format!(
                "channel {ch} is flagged {} (a broken coil or an open tank reads so)",
                reading.quality.rejecting_names().join(", ")
            ));
        } else if let (Some(f), Some(want)) = (f, expected[ch])
            && !(0.8..=1.2).contains(&(f / want))
        {
            bad.push(format!(
                "channel {ch} oscillates at {:.3} MHz, the model expects {:.3} MHz ± 20 %: check its coil and its {:.0} pF capacitor",
                f * 1e-6,
                want * 1e-6,
                cfg.tank_capacitance_f[ch] * 1e12
            ));
        }
    }
    if bad.is_empty() { Check::pass("channels", seen.join(", ")) } else { Check::fail("channels", bad.join("; ")) }
}

/// Whether the DAC is set up as the firmware sets it, and whether its EEPROM
/// would vent the joint at a power-up.
pub fn dac_state(d: &DacReadback) -> Check {
    let names = ["A", "B", "C", "D"];
    let mut bad = Vec::new();
    if !d.powered {
        bad.push("the DAC reports no power-on reset (POR low): its supply".to_string());
    }
    for (ch, c) in d.input.iter().enumerate() {
        if !c.vref_internal {
            bad.push(format!("channel {} runs on VDD as its reference, so its full scale is the USB rail", names[ch]));
        }
        if !c.gain2 && c.vref_internal {
            bad.push(format!("channel {} is at gain 1: half the full scale the regulators expect", names[ch]));
        }
        if c.pd != 0 {
            bad.push(format!("channel {} is powered down (PD = {:02b})", names[ch], c.pd));
        }
    }
    if !d.eeprom_vented() {
        bad.push(format!(
            "its EEPROM powers up at codes {:?} ({}): between power-up and the firmware's first write the joint would be pressurised; run bellows device dac --persist-safe",
            d.eeprom.map(|c| c.code),
            if d.eeprom[0].vref_internal { "internal reference" } else { "VDD reference" }
        ));
    }
    if bad.is_empty() {
        Check::pass(
            "dac_state",
            format!("internal 2.048 V reference at gain 2 on all four; codes {:?}; EEPROM vented", d.input.map(|c| c.code)),
        )
    } else {
        Check::fail("dac_state", bad.join("; "))
    }
}

async fn dac_loopback(j: &JointRuntime, air_on_ok: bool, cancel: &tokio_util::sync::CancellationToken) -> Check {
    let cfg = j.config();
    if !air_on_ok {
        return Check::skip("dac_loopback", "skipped: pass --air-on-ok with the air supply on (it puts 20 kPa on one bellows at a time)");
    }
    if cfg.regulators.channels.iter().any(|c| c.monitor_full_scale_v.is_none()) {
        return Check::skip(
            "dac_loopback",
            "skipped: not every regulator has a monitor configured ([joints.regulators] monitor_full_scale_v)",
        );
    }
    let link = j.link();
    let monitors = || -> Option<[f64; 4]> {
        let m = link.monitor_counts()?;
        let ch = &cfg.regulators.channels;
        Some([0, 1, 2, 3].map(|i| ch[i].monitor_pa(m[i]).unwrap_or(f64::NAN)))
    };
    let low = 0.25 * LOOPBACK_PA;
    let high = 0.5 * LOOPBACK_PA;
    let mut found = Vec::new();
    let mut bad = Vec::new();
    for ch in 0..4 {
        // Vented first, so that only this step's bellows can read high.
        if let Err(e) = link.set_pressures_pa([0.0; 4]).await {
            bad.push(format!("venting was refused: {e}"));
            break;
        }
        j.control().set_commanded([0.0; 4]);
        settle(j.clock().as_ref(), &monitors, cancel, |m| m.iter().all(|x| *x < low)).await;
        let mut p = [0.0; 4];
        p[ch] = LOOPBACK_PA;
        if let Err(e) = link.set_pressures_pa(p).await {
            bad.push(format!("bellows {}: the command was refused: {e}", ch + 1));
            continue;
        }
        j.control().set_commanded(p);
        let last = settle(j.clock().as_ref(), &monitors, cancel, |m| {
            m.iter().filter(|x| **x > high).count() == 1 && m.iter().filter(|x| **x > low).count() == 1
        })
        .await;
        let Some(m) = last else {
            bad.push("no monitor reading from the bridge".into());
            break;
        };
        let risen: Vec<usize> = (0..4).filter(|i| m[*i] > high).collect();
        found.push(format!("bellows {} → monitors {:?} kPa", ch + 1, m.map(|x| (x / 1e3).round())));
        let letter = ["A", "B", "C", "D"];
        match risen[..] {
            [r] if r == ch => {}
            [] => bad.push(format!(
                "commanding bellows {} to {:.0} kPa raised no monitor: the air supply is off, or its regulator or its DAC channel is not connected",
                ch + 1,
                LOOPBACK_PA / 1e3
            )),
            [r] => bad.push(format!(
                "commanding bellows {} raised the monitor of bellows {}: DAC channels {} and {} are wired to each other's regulator",
                ch + 1,
                r + 1,
                letter[ch.min(r)],
                letter[ch.max(r)]
            )),
            _ => bad.push(format!(
                "commanding bellows {} raised the monitors of bellows {:?}",
                ch + 1,
                risen.iter().map(|r| r + 1).collect::<Vec<_>>()
            )),
        }
    }
    // The session's end: the rest state.
    let rest = cfg.regulators.safe_pa;
    if link.set_pressures_pa(rest).await.is_ok() {
        j.control().set_commanded(rest);
    }
    if bad.is_empty() { Check::pass("dac_loopback", found.join("; ")) } else { Check::fail("dac_loopback", bad.join("; ")) }
}

/// The monitors once `done` holds, once they have held still for
/// [`STILL_FOR`] without it (a bellows that does not rise, or the wrong
/// one risen, will not change its mind), or after 3 s: a regulator takes
/// tens to hundreds of ms, and the monitors come with each 100 ms status frame.
async fn settle(
    clock: &dyn bellows_device::clock::Clock,
    monitors: &impl Fn() -> Option<[f64; 4]>,
    cancel: &tokio_util::sync::CancellationToken,
    done: impl Fn(&[f64; 4]) -> bool,
) -> Option<[f64; 4]> {
    let started = clock.now();
    let deadline = started + Duration::from_secs(3);
    let mut last: Option<[f64; 4]> = None;
    let mut still_since = started;
    while clock.now() < deadline && !cancel.is_cancelled() {
        clock.sleep(Duration::from_millis(100)).await;
        let now = monitors();
        if now.as_ref().is_some_and(&done) {
            return now;
        }
        let moved = match (last, now) {
            (Some(a), Some(b)) => a.iter().zip(b).any(|(x, y)| (x - y).abs() > STILL_PA || x.is_nan() != y.is_nan()),
            _ => true,
        };
        if moved {
            still_since = clock.now();
        } else if clock.now().saturating_duration_since(still_since) >= STILL_FOR {
            return now;
        }
        last = now;
    }
    last
}

/// How long the monitors must hold within [`STILL_PA`] for a loopback step
/// to be judged without waiting out its 3 s.
const STILL_FOR: Duration = Duration::from_millis(700);

/// A change of a monitor reading smaller than this is noise, Pa.
const STILL_PA: f64 = 1.5e3;

fn twi_speed(scope: Option<StatusScope>, ldc: &bellows_device::ldc1614::LdcConfig) -> Check {
    let Some(s) = scope.filter(|s| s.register_read_ticks > 0) else {
        return Check::skip("twi_speed", "skipped: the firmware reports no register read time (a firmware before 0.2, or no set read yet)");
    };
    let us = s.register_read_us();
    let hz = REGISTER_READ_BIT_TIMES / (us * 1e-6);
    let budget = ldc.read_budget_at(us * 1e-6);
    let seen = format!(
        "one register read took {us:.1} µs by the firmware's timer: {REGISTER_READ_BIT_TIMES} bit times at an effective {:.0} kHz (the bus's rate with the firmware's time between steps)",
        hz * 1e-3
    );
    if budget.whole() {
        Check::pass("twi_speed", format!("{seen}; a set's nine reads fit the configuration with {:.0} µs to spare", budget.slack_s * 1e6))
    } else {
        Check::fail(
            "twi_speed",
            format!(
                "{seen}: too slow for the configuration ({budget}). Check the pull-ups (4.7 kΩ on each side of the level shifter for 400 kHz) and the bus's length and capacitance"
            ),
        )
    }
}

fn intb(window: Option<(StatusScope, StatusScope)>) -> Check {
    let Some((a, b)) = window else {
        return Check::skip("intb", "skipped: the firmware reports no INT0 count (a firmware before 0.2, or no status frame)");
    };
    let edges = b.int0_edges.wrapping_sub(a.int0_edges);
    let sets = b.sets_read.wrapping_sub(a.sets_read);
    if edges == 0 {
        return Check::fail(
            "intb",
            "no falling edge reached D2 (INT0): check INTB through the level shifter, and that the chip converts (data_ready)",
        );
    }
    Check::of(
        "intb",
        f64::from(sets) >= 0.99 * f64::from(edges) && sets <= edges + 2,
        format!(
            "{edges} INTB edges, {sets} sets read between two status frames{}",
            if b.intb_low != 0 { "; INTB low at the last" } else { "" }
        ),
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use bellows_device::dac::DacChannel;

    #[test]
    fn the_dac_state_check_names_a_used_eeprom_and_a_part_on_vdd() {
        let good = DacReadback { input: [DacChannel::VENTED; 4], eeprom: [DacChannel::VENTED; 4], ready: true, powered: true };
        assert!(dac_state(&good).ok, "{:?}", dac_state(&good));
        let used = DacReadback { eeprom: [DacChannel { code: 2000, ..DacChannel::VENTED }; 4], ..good };
        let c = dac_state(&used);
        assert!(!c.ok && c.detail.contains("--persist-safe") && c.detail.contains("2000"), "{c:?}");
        let vdd = DacReadback { input: [DacChannel { vref_internal: false, ..DacChannel::VENTED }; 4], ..good };
        assert!(dac_state(&vdd).detail.contains("USB rail"));
    }

    #[test]
    fn twi_speed_reads_the_bus_rate_from_one_register_read() {
        let ldc = bellows_device::ldc1614::LdcConfig::default();
        // 48 bit times at 357 kHz (400 kHz with 300 ns rise) is 134.4 µs: 269 ticks of 0.5 µs.
        let s = StatusScope { register_read_ticks: 269, ..Default::default() };
        let c = twi_speed(Some(s), &ldc);
        assert!(c.ok && c.detail.contains("357 kHz"), "{c:?}");
        // A 100 kHz bus: 480 µs a read, and channel 0 is read after its next result.
        let slow = StatusScope { register_read_ticks: 960, ..Default::default() };
        let c = twi_speed(Some(slow), &ldc);
        assert!(!c.ok && c.detail.contains("pull-ups"), "{c:?}");
        assert!(twi_speed(None, &ldc).skipped);
    }

    #[test]
    fn intb_compares_edges_with_sets() {
        let a = StatusScope { int0_edges: 100, sets_read: 90, ..Default::default() };
        assert!(intb(Some((a, StatusScope { int0_edges: 200, sets_read: 190, ..a }))).ok);
        assert!(!intb(Some((a, StatusScope { int0_edges: 200, sets_read: 120, ..a }))).ok);
        assert!(!intb(Some((a, a))).ok);
    }
}
