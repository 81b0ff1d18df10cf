//! An emulated LDC1614: the register semantics and the run-time behaviour the
//! host driver and a firmware meet on the real part. Each behaviour names
//! its source (DS-A = SNOSCY9A, AN959 = SNOA959; device-facts.md §1, §8);
//! docs/simulator.md lists them all.
//!
//! - IDs and reset values; RESET_DEV; sleep on power-up (DS-A §7.6).
//! - Leaving sleep starts conversions 16 384/f_INT later; entering sleep
//!   clears results and errors but keeps the configuration (DS-A §7.4.2).
//! - Autoscan lands results **channel by channel**: each channel's result
//!   register is overwritten when that channel's conversion ends, one dwell
//!   (settle + conversion + switch delay) after the previous channel's; DRDY
//!   rises when the last channel of the sequence lands (DS-A §8.1.9, Fig. 58).
//!   A reader that lags gets a set mixed from two conversions, as on the part.
//! - STATUS.DRDY and the STATUS error bits are updated only for conditions
//!   whose `*_2INT` bit is set in ERROR_CONFIG; the `*_2OUT` bits gate the
//!   DATAx_MSB error bits (DS-A Table 26; AN959 §2.2, §3).
//! - INTB is asserted while STATUS holds a reported condition and INTB_DIS
//!   is clear; reading STATUS de-asserts it (DS-A §8.1.8). [`EmulatedLdc::advance`]
//!   stops at each assertion and returns its time: the edge a firmware waits on.
//! - Reading STATUS clears UNREADCONVx as well as the error bits, ERR_CHAN
//!   and DRDY (AN959 §2.1; E2E 884830); reading DATAx_MSB clears its
//!   UNREADCONVx and latches the LSB that belongs to it (DS-A §7.5.3).
//! - Sensor amplitude from the drive current and each coil's RP
//!   (V_p = 4·I·R_P/π, DS-A eq. 12): amplitude flags outside 1.2–1.8 V with
//!   the data still valid (AN959 Table 2 note 4). Below 0.6 V the tank does
//!   not oscillate: in autoscan a zero count with amplitude errors (AN959
//!   §3.3), in single-channel mode the sensor watchdog.
//! - ERR_OR when f_SENSOR/FIN exceeds f_REF (AN959 §3.2); between f_REF/4 and
//!   f_REF the code is simply above 2²⁶, the soft over-range a host rejects.
//! - Changing IDRIVE shifts the code (DS-A §8.1.5): the oscillator's
//!   frequency moves with its amplitude by a per-channel coefficient drawn
//!   from the seed. TI gives no figure; docs/simulator.md states the size.
//! - With RP_OVERRIDE_EN = 0 the chip picks INIT_IDRIVE itself (§8.1.5.2).
//! - Frequency noise from the TI resolution model.
//!
//! Every result carries the number of the conversion set it belongs to, and
//! each DATAx_MSB read records which set it latched: the ground truth against
//! which a bridge's claim that a sample is one whole set is checked.

use bellows_model::sim::ldc::{ConversionSettings, DATA_MAX, ideal_code, resolution_hz};
use bellows_model::sim::rng::SimRng;

use crate::ldc1614::registers::{self as reg, config, error_config, mux_config, status};

/// The internal oscillator's typical frequency, hertz (timing of wake-up and watchdogs).
pub const F_INT_HZ: f64 = 43.4e6;

/// Amplitude at which the IDRIVE-dependent frequency shift is zero, volts
/// (the middle of the 1.2–1.8 V window TI asks for).
pub const SHIFT_REFERENCE_V: f64 = 1.5;

/// Typical size of the amplitude-dependent frequency shift, parts per
/// million of f_SENSOR per volt of amplitude change. An assumption (TI gives
/// no figure, DS-A §8.1.5 says only that the code shifts): chosen so that one
/// IDRIVE step (about 16 % in current, 0.24 V at 1.5 V) moves a 4.6 MHz
/// tank by about 25 Hz, ten times the conversion noise at RCOUNT 0xFFFF and
/// large next to the 0.1 % a bend moves it. Each channel's coefficient is
/// this times (1 + 0.3·N(0, 1)), drawn from the chip's seed.
pub const SHIFT_PPM_PER_V: f64 = 20.0;

pub use crate::ldc1614::drive::{amplitude_v, idrive_current_a};

/// One channel's latest conversion, before it is read.
#[derive(Debug, Clone, Copy, Default)]
struct Conversion {
    code: u32,
    ur: bool,
    or: bool,
    wd: bool,
    ahe: bool,
    ale: bool,
    zc: bool,
    /// The conversion set this result belongs to (0: none yet).
    set: u64,
}

/// The chip's state.
#[derive(Debug, Clone)]
pub struct EmulatedLdc {
    regs: [u16; 128],
    shadow: [Conversion; 4],
    latched_lsb: [u16; 4],
    /// The set of the result each channel's last DATAx_MSB read latched.
    latched_set: [u64; 4],
    status: u16,
    /// When conversions (re)start after leaving sleep, seconds.
    active_from_s: Option<f64>,
    /// When the next channel's conversion ends, seconds (NaN: not scheduled yet).
    next_landing_s: f64,
    /// Position in the autoscan sequence of the channel converting now.
    scan_pos: usize,
    /// Number of the set being converted.
    set_in_progress: u64,
    /// Whether INTB was asserted after the last event.
    intb: bool,
    /// Time of the last DRDY (end of a set), seconds.
    last_drdy_s: Option<f64>,
    /// Parallel resistance of each tank, ohms.
    rp_ohm: [f64; 4],
    /// Frequency shift per volt of amplitude change, relative, per channel.
    shift_per_v: [f64; 4],
    /// Whether conversion noise is added.
    pub noise: bool,
    /// Emulate an LDC1612: the same IDs, but only channels 0 and 1 exist.
    /// DS-A's MUX_CONFIG table marks RR_SEQUENCE b01 and b10 "LDC1614 only"
    /// and does not say what an LDC1612 does with them; the emulation assumes
    /// it scans the two channels it has, so DATA2/DATA3 never change.
    pub two_channel: bool,
    /// Times the chip woke with automatic amplitude control (RP_OVERRIDE_EN
    /// off): each is a drive-current calibration, whose code shift a host must
    /// not cause on a reconnect.
    pub auto_amplitude_wakes: u64,
    rng: SimRng,
    /// Conversion sets completed since start.
    pub sets_completed: u64,
}

/// The I²C transaction was not acknowledged.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Nack;

impl EmulatedLdc {
    /// A chip just powered up (sleeping, reset values) with tanks of parallel resistance `rp_ohm`.
    pub fn new(rp_ohm: [f64; 4], seed: u64) -> Self {
        let mut rng = SimRng::new(seed);
        let shift_per_v = [0; 4].map(|_| SHIFT_PPM_PER_V * 1e-6 * (1.0 + 0.3 * rng.normal()));
        let mut chip = EmulatedLdc {
            regs: [0; 128],
            shadow: [Conversion::default(); 4],
            latched_lsb: [0; 4],
            latched_set: [0; 4],
            status: 0,
            active_from_s: None,
            next_landing_s: f64::NAN,
            scan_pos: 0,
            set_in_progress: 1,
            intb: false,
            last_drdy_s: None,
            rp_ohm,
            shift_per_v,
            noise: true,
            two_channel: false,
            auto_amplitude_wakes: 0,
            rng,
            sets_completed: 0,
        };
        chip.reset();
        chip
    }

    fn reset(&mut self) {
        for a in 0..128u8 {
            self.regs[usize::from(a)] = reg::reset_value(a);
        }
        self.clear_results();
        self.active_from_s = None;
    }

    fn clear_results(&mut self) {
        self.shadow = [Conversion::default(); 4];
        self.latched_lsb = [0; 4];
        self.status = 0;
        self.intb = false;
        self.next_landing_s = f64::NAN;
        self.scan_pos = 0;
    }

    /// Changes a tank's parallel resistance (a broken or shorted coil).
    pub fn set_rp_ohm(&mut self, ch: usize, rp: f64) {
        if let Some(slot) = self.rp_ohm.get_mut(ch) {
            *slot = rp;
        }
    }

    /// The relative frequency shift per volt of amplitude of each channel.
    pub fn shift_per_v(&self) -> [f64; 4] {
        self.shift_per_v
    }

    fn sleeping(&self) -> bool {
        self.regs[usize::from(reg::CONFIG)] & config::SLEEP_MODE_EN != 0
    }

    /// f_REF of a channel from CLOCK_DIVIDERSx and the clock, hertz.
    pub fn f_ref_hz(&self, ch: usize, f_clk_hz: f64) -> f64 {
        let div = self.regs[usize::from(reg::clock_dividers(ch))] & 0x3FF;
        f_clk_hz / f64::from(div.max(1))
    }

    fn settings(&self, ch: usize, f_clk_hz: f64) -> ConversionSettings {
        ConversionSettings {
            f_ref_hz: self.f_ref_hz(ch, f_clk_hz),
            fin_divider: u32::from((self.regs[usize::from(reg::clock_dividers(ch))] >> 12).max(1)),
            offset: self.regs[usize::from(reg::offset(ch))],
            rcount: self.regs[usize::from(reg::rcount(ch))],
        }
    }

    fn autoscan(&self) -> bool {
        self.regs[usize::from(reg::MUX_CONFIG)] & mux_config::AUTOSCAN_EN != 0
    }

    /// IDRIVE of each channel as written to DRIVE_CURRENTx [15:11].
    pub fn idrive(&self) -> [u16; 4] {
        std::array::from_fn(|ch| self.regs[usize::from(reg::drive_current(ch))] >> 11)
    }

    /// Whether CONFIG selects CLKIN (REF_CLK_SRC = 1) rather than the internal oscillator.
    pub fn external_clock(&self) -> bool {
        self.regs[usize::from(reg::CONFIG)] & config::REF_CLK_SRC != 0
    }

    fn active_channels(&self) -> &'static [usize] {
        let mux = self.regs[usize::from(reg::MUX_CONFIG)];
        if self.autoscan() {
            if self.two_channel {
                return &[0, 1];
            }
            match (mux >> mux_config::RR_SEQUENCE_SHIFT) & 0b11 {
                0b01 => &[0, 1, 2],
                0b10 => &[0, 1, 2, 3],
                _ => &[0, 1],
            }
        } else {
            const SINGLE: [[usize; 1]; 4] = [[0], [1], [2], [3]];
            &SINGLE[usize::from(self.regs[usize::from(reg::CONFIG)] >> config::ACTIVE_CHAN_SHIFT) & 3]
        }
    }

    /// How long channel `ch` occupies the converter, seconds: in autoscan its
    /// dwell (settle + conversion + switch delay, DS-A eq. 7–9), in
    /// single-channel mode the conversion alone (no re-settling between results).
    pub fn dwell_s(&self, ch: usize, f_clk_hz: f64) -> f64 {
        let s = self.settings(ch, f_clk_hz);
        let conversion = (16.0 * f64::from(s.rcount) + 4.0) / s.f_ref_hz;
        if !self.autoscan() {
            return conversion;
        }
        let sc = self.regs[usize::from(reg::settlecount(ch))];
        let settle = if sc <= 1 { 32.0 } else { 16.0 * f64::from(sc) } / s.f_ref_hz;
        settle + conversion + 692e-9 + 5.0 / s.f_ref_hz
    }

    /// Duration of one conversion set, seconds.
    pub fn set_period_s(&self, f_clk_hz: f64) -> f64 {
        self.active_channels().iter().map(|&ch| self.dwell_s(ch, f_clk_hz)).sum()
    }

    /// Drive current of a channel now, and whether the chip chose it.
    fn drive_code(&self, ch: usize) -> u16 {
        let cfg = self.regs[usize::from(reg::CONFIG)];
        if cfg & config::RP_OVERRIDE_EN != 0 { self.regs[usize::from(reg::drive_current(ch))] >> 11 } else { self.auto_idrive(ch) }
    }

    /// The code automatic amplitude control settles on: closest to 1.5 V.
    fn auto_idrive(&self, ch: usize) -> u16 {
        crate::ldc1614::drive::idrive_for_rp(self.rp_ohm[ch])
    }

    /// Whether INTB is asserted (low) now.
    pub fn intb_asserted(&self) -> bool {
        self.intb
    }

    /// When the last conversion set ended (DRDY), seconds.
    pub fn last_drdy_s(&self) -> Option<f64> {
        self.last_drdy_s
    }

    /// When the set in progress ends (its last channel lands), seconds; `None`
    /// while asleep or before the first conversion is scheduled.
    pub fn next_set_end_s(&self, f_clk_hz: f64) -> Option<f64> {
        if self.sleeping() || self.next_landing_s.is_nan() {
            return self.active_from_s.filter(|_| !self.sleeping()).map(|t| t + self.set_period_s(f_clk_hz));
        }
        let chans = self.active_channels();
        let rest: f64 = chans.iter().skip(self.scan_pos + 1).map(|&ch| self.dwell_s(ch, f_clk_hz)).sum();
        Some(self.next_landing_s + rest)
    }

    /// The conversion set each channel's last DATAx_MSB read latched (0 before any).
    pub fn latched_sets(&self) -> [u64; 4] {
        self.latched_set
    }

    /// Runs every channel conversion that ends by `now_s`, in order, and stops
    /// early at the first that asserts INTB, returning its time: a firmware
    /// waiting on INTB reacts there. `frequencies_hz` gives the four tank
    /// frequencies at a time. Call again (with the same or a later `now_s`)
    /// to go on.
    pub fn advance(&mut self, now_s: f64, f_clk_hz: f64, mut frequencies_hz: impl FnMut(f64) -> [f64; 4]) -> Option<f64> {
        let start = self.active_from_s?;
        if self.sleeping() || now_s < start {
            return None;
        }
        let chans = self.active_channels();
        if self.next_landing_s.is_nan() {
            self.scan_pos = 0;
            self.next_landing_s = start + self.dwell_s(chans[0], f_clk_hz);
        }
        // A host far behind loses data anyway; do not emulate thousands of sets at once.
        let period = self.set_period_s(f_clk_hz).max(1e-6);
        if now_s - self.next_landing_s > 1000.0 * period {
            let skipped = ((now_s - self.next_landing_s) / period).floor() - 1.0;
            self.next_landing_s += skipped * period;
            self.set_in_progress += skipped as u64;
        }
        while self.next_landing_s <= now_s {
            let t = self.next_landing_s;
            let ch = chans[self.scan_pos.min(chans.len() - 1)];
            let f = frequencies_hz(t)[ch];
            self.land(ch, f, f_clk_hz);
            let last = self.scan_pos + 1 >= chans.len();
            if last {
                self.end_set(t);
                self.scan_pos = 0;
            } else {
                self.scan_pos += 1;
            }
            self.next_landing_s = t + self.dwell_s(chans[self.scan_pos], f_clk_hz);
            let was = self.intb;
            self.update_intb();
            if self.intb && !was {
                return Some(t);
            }
        }
        None
    }

    /// Completes one whole conversion set now, whatever the timing registers
    /// say: the bridge's stress mode, which ignores I²C and conversion time.
    /// A documented shortcut: every channel lands at `now_s` together.
    pub fn force_set(&mut self, now_s: f64, f_clk_hz: f64, f: [f64; 4]) {
        if self.sleeping() || self.active_from_s.is_none_or(|t| now_s < t) {
            return;
        }
        for &ch in self.active_channels() {
            self.land(ch, f[ch], f_clk_hz);
        }
        self.end_set(now_s);
        self.update_intb();
    }

    /// INTB follows STATUS: asserted while it holds a reported condition, unless INTB_DIS.
    fn update_intb(&mut self) {
        self.intb = self.regs[usize::from(reg::CONFIG)] & config::INTB_DIS == 0 && self.status & (status::DRDY | status::ERRORS) != 0;
    }

    fn end_set(&mut self, t: f64) {
        if self.regs[usize::from(reg::ERROR_CONFIG)] & error_config::DRDY_2INT != 0 {
            self.status |= status::DRDY;
        }
        self.last_drdy_s = Some(t);
        self.sets_completed += 1;
        self.set_in_progress += 1;
    }

    /// One channel's conversion ends: its result register is overwritten.
    fn land(&mut self, ch: usize, f_sensor: f64, f_clk_hz: f64) {
        let cfg = self.regs[usize::from(reg::CONFIG)];
        let ec = self.regs[usize::from(reg::ERROR_CONFIG)];
        let s = self.settings(ch, f_clk_hz);
        let code_i = self.drive_code(ch);
        if cfg & config::AUTO_AMP_DIS == 0 && cfg & config::RP_OVERRIDE_EN == 0 {
            // INIT_IDRIVE [10:6] reports the automatically chosen code.
            let r = &mut self.regs[usize::from(reg::drive_current(ch))];
            *r = (*r & !(0x1F << 6)) | (code_i << 6);
        }
        let vp = amplitude_v(code_i, self.rp_ohm[ch]);
        let mut c = Conversion { ahe: vp > 1.8, ale: vp < 1.2, set: self.set_in_progress, ..Default::default() };
        if vp < 0.6 || !f_sensor.is_finite() || f_sensor <= 0.0 {
            // No oscillation. Sequential mode counts zero cycles; only
            // continuous single-channel mode has a sensor watchdog (AN959 §3.3).
            c.code = 0;
            if self.autoscan() {
                c.zc = true;
            } else {
                c.wd = true;
                c.ur = true;
            }
        } else {
            // The oscillator's frequency moves with its amplitude (DS-A §8.1.5).
            let f = f_sensor * (1.0 + self.shift_per_v[ch] * (vp - SHIFT_REFERENCE_V));
            let noisy = if self.noise { f + resolution_hz(&s, f) * self.rng.normal() } else { f };
            let f_in = noisy / f64::from(s.fin_divider);
            let raw = f_in * (1u64 << 28) as f64 / s.f_ref_hz - f64::from(s.offset) * 4096.0;
            c.code = ideal_code(&s, noisy);
            c.or = f_in > s.f_ref_hz || raw >= f64::from(DATA_MAX);
            c.ur = raw <= 0.0;
        }
        // STATUS reports only the conditions routed to INTB (DS-A Table 26).
        let bits = [
            (c.ur, error_config::UR_ERR2INT, status::ERR_UR),
            (c.or, error_config::OR_ERR2INT, status::ERR_OR),
            (c.wd, error_config::WD_ERR2INT, status::ERR_WD),
            (c.ahe, error_config::AH_ERR2INT, status::ERR_AHE),
            (c.ale, error_config::AL_ERR2INT, status::ERR_ALE),
            (c.zc, error_config::ZC_ERR2INT, status::ERR_ZC),
        ]
        .iter()
        .filter(|(on, routed, _)| *on && ec & routed != 0)
        .fold(0, |acc, (_, _, b)| acc | b);
        // STATUS holds the first reported error until it is read.
        if bits != 0 && self.status & status::ERRORS == 0 {
            self.status = (self.status & !(0b11 << status::ERR_CHAN_SHIFT)) | ((ch as u16) << status::ERR_CHAN_SHIFT) | bits;
        }
        self.shadow[ch] = c;
        self.status |= status::unreadconv(ch);
    }

    /// An I²C register write at time `now_s`.
    pub fn write(&mut self, addr: u8, value: u16, now_s: f64) -> Result<(), Nack> {
        if !reg::exists(addr) {
            return Err(Nack);
        }
        match addr {
            reg::RESET_DEV => {
                if value & 0x8000 != 0 {
                    self.reset();
                }
            }
            // Read-only registers: the write is acknowledged and has no effect.
            0x00..=0x07 | reg::STATUS | reg::MANUFACTURER_ID | reg::DEVICE_ID => {}
            reg::CONFIG => {
                let was_sleeping = self.sleeping();
                self.regs[usize::from(addr)] = value;
                let sleeping = self.sleeping();
                if was_sleeping && !sleeping {
                    if value & config::RP_OVERRIDE_EN == 0 {
                        self.auto_amplitude_wakes += 1;
                    }
                    self.active_from_s = Some(now_s + 16_384.0 / F_INT_HZ);
                    self.next_landing_s = f64::NAN;
                } else if !was_sleeping && sleeping {
                    // Sleep keeps the configuration but clears results and errors.
                    self.clear_results();
                    self.active_from_s = None;
                }
            }
            reg::MUX_CONFIG => {
                // Bits 12:3 are reserved and always read back as 0x208.
                self.regs[usize::from(addr)] = (value & !0x1FF8) | mux_config::RESERVED;
            }
            a if (reg::DRIVE_CURRENT0..reg::DRIVE_CURRENT0 + 4).contains(&a) => {
                // INIT_IDRIVE [10:6] is read-only; bits [5:0] reserved.
                let r = &mut self.regs[usize::from(addr)];
                *r = (value & 0xF800) | (*r & 0x07C0);
            }
            _ => self.regs[usize::from(addr)] = value,
        }
        Ok(())
    }

    /// An I²C register read at time `now_s`.
    pub fn read(&mut self, addr: u8) -> Result<u16, Nack> {
        if !reg::exists(addr) {
            return Err(Nack);
        }
        Ok(match addr {
            0x00..=0x07 => {
                let ch = usize::from(addr / 2);
                if addr.is_multiple_of(2) {
                    let c = self.shadow[ch];
                    let ec = self.regs[usize::from(reg::ERROR_CONFIG)];
                    let mut msb = ((c.code >> 16) & 0x0FFF) as u16;
                    if c.ur && ec & error_config::UR_ERR2OUT != 0 {
                        msb |= reg::data::ERR_UR;
                    }
                    if c.or && ec & error_config::OR_ERR2OUT != 0 {
                        msb |= reg::data::ERR_OR;
                    }
                    if c.wd && ec & error_config::WD_ERR2OUT != 0 {
                        msb |= reg::data::ERR_WD;
                    }
                    if (c.ahe && ec & error_config::AH_ERR2OUT != 0) || (c.ale && ec & error_config::AL_ERR2OUT != 0) {
                        msb |= reg::data::ERR_AE;
                    }
                    self.latched_lsb[ch] = (c.code & 0xFFFF) as u16;
                    self.latched_set[ch] = c.set;
                    self.status &= !status::unreadconv(ch);
                    msb
                } else {
                    // The LSB belongs to the last MSB read, not to the newest conversion.
                    self.latched_lsb[ch]
                }
            }
            reg::STATUS => {
                let s = self.status;
                // Reading STATUS clears the error bits, ERR_CHAN, DRDY and every
                // UNREADCONVx (AN959 §2.1), and so de-asserts INTB.
                self.status = 0;
                self.intb = false;
                s
            }
            a => self.regs[usize::from(a)],
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ldc1614::LdcConfig;

    const F_CLK: f64 = 40e6;
    const WAKE: f64 = 16_384.0 / F_INT_HZ;
    const F: [f64; 4] = [4.6e6, 4.7e6, 4.8e6, 4.9e6];

    fn configured_with(rp: f64, cfg: &LdcConfig) -> EmulatedLdc {
        let mut chip = EmulatedLdc::new([rp; 4], 1);
        chip.noise = false;
        for (a, v) in cfg.register_writes().expect("valid") {
            chip.write(a, v, 0.0).expect("exists");
        }
        chip
    }

    fn configured(rp: f64) -> EmulatedLdc {
        configured_with(rp, &LdcConfig::default())
    }

    /// Runs to `t`, through every INTB edge on the way.
    fn run_to(chip: &mut EmulatedLdc, t: f64, f: [f64; 4]) -> Vec<f64> {
        let mut edges = Vec::new();
        while let Some(e) = chip.advance(t, F_CLK, |_| f) {
            edges.push(e);
        }
        edges
    }

    #[test]
    fn ids_reset_values_and_missing_registers() {
        let mut chip = EmulatedLdc::new([60e3; 4], 1);
        assert_eq!(chip.read(reg::MANUFACTURER_ID), Ok(0x5449));
        assert_eq!(chip.read(reg::DEVICE_ID), Ok(0x3055));
        assert_eq!(chip.read(reg::CONFIG), Ok(0x2801));
        assert_eq!(chip.read(reg::MUX_CONFIG), Ok(0x020F));
        assert_eq!(chip.read(reg::rcount(2)), Ok(0x0080));
        assert_eq!(chip.read(0x1D), Err(Nack));
        chip.write(reg::rcount(0), 0x1234, 0.0).expect("exists");
        chip.write(reg::RESET_DEV, 0x8000, 0.0).expect("exists");
        assert_eq!(chip.read(reg::rcount(0)), Ok(0x0080));
    }

    /// DS-A §8.1.9, Fig. 58: in autoscan each channel's result lands one dwell
    /// after the previous channel's, and DRDY (with INTB) comes with the last.
    #[test]
    fn autoscan_results_land_channel_by_channel() {
        let mut chip = configured(60e3);
        let d = chip.dwell_s(0, F_CLK);
        // Nothing before the wake-up.
        assert!(run_to(&mut chip, WAKE * 0.99, F).is_empty());
        assert!(run_to(&mut chip, WAKE + 1.01 * d, F).is_empty(), "no INTB after one channel");
        let st = chip.read(reg::STATUS).expect("exists");
        assert_eq!(st, status::unreadconv(0), "only channel 0 has landed, and no DRDY: {st:#06x}");
        let edges = run_to(&mut chip, WAKE + 4.01 * d, F);
        assert_eq!(edges.len(), 1);
        assert!((edges[0] - (WAKE + 4.0 * d)).abs() < 1e-12, "the edge is the last channel's landing");
        assert!(chip.intb_asserted());
        let st = chip.read(reg::STATUS).expect("exists");
        assert_eq!(st & status::DRDY, status::DRDY);
        assert!(!chip.intb_asserted(), "reading STATUS de-asserts INTB");
        assert_eq!(chip.last_drdy_s(), Some(edges[0]));
    }

    /// A reader that lags behind the edge by more than one dwell latches
    /// channel 0 from the next set: a mixed set, as the part gives it.
    #[test]
    fn a_slow_reader_gets_a_mixed_set_and_a_fast_one_does_not() {
        let mut chip = configured(60e3);
        let d = chip.dwell_s(0, F_CLK);
        let edge = run_to(&mut chip, WAKE + 4.0 * d + 1e-9, F)[0];
        // Fast: every channel read within its own dwell of the edge.
        for ch in 0..4 {
            run_to(&mut chip, edge + (ch as f64 + 0.5) * d, F);
            chip.read(reg::data_msb(ch)).expect("exists");
        }
        let sets = chip.latched_sets();
        assert!(sets.iter().all(|&s| s == sets[0]), "{sets:?}");
        // Without a STATUS read INTB stays asserted: the next set makes no edge.
        assert!(run_to(&mut chip, edge + 4.0 * d + 1e-9, F).is_empty());
        chip.read(reg::STATUS).expect("exists");
        // Slow: wait 1.5 dwells after the next edge, then read 0..3.
        let edge = run_to(&mut chip, edge + 8.0 * d + 1e-9, F)[0];
        run_to(&mut chip, edge + 1.5 * d, F);
        for ch in 0..4 {
            chip.read(reg::data_msb(ch)).expect("exists");
        }
        let sets = chip.latched_sets();
        assert_eq!(sets[0], sets[3] + 1, "channel 0 comes from the next set: {sets:?}");
    }

    /// DS-A Table 26, AN959 §2.2: STATUS and INTB see only what ERROR_CONFIG
    /// routes there; the *_2OUT bits gate the DATAx_MSB flags; INTB_DIS masks INTB.
    #[test]
    fn error_config_routes_status_intb_and_data_flags() {
        let cfg = LdcConfig { error_config: 0, ..Default::default() };
        // IDRIVE 1 on 500 Ω: no oscillation, a zero count with low amplitude.
        let mut chip = configured_with(500.0, &cfg);
        let d = chip.dwell_s(0, F_CLK);
        assert!(run_to(&mut chip, WAKE + 8.5 * d, F).is_empty(), "nothing routed to INTB: no edge");
        assert_eq!(chip.read(reg::STATUS).expect("exists") & !0x000F, 0, "no DRDY, no error bits");
        assert_eq!(chip.read(reg::data_msb(0)).expect("exists"), 0, "no 2OUT bits: a bare zero code");
        // Route low amplitude and zero count to INTB and ERR_AE to the data.
        let ec = error_config::AL_ERR2INT | error_config::ZC_ERR2INT | error_config::AL_ERR2OUT;
        chip.write(reg::ERROR_CONFIG, ec, WAKE + 8.5 * d).expect("exists");
        let edges = run_to(&mut chip, WAKE + 9.5 * d, F);
        assert_eq!(edges.len(), 1, "the error itself asserts INTB");
        let st = chip.read(reg::STATUS).expect("exists");
        assert_eq!(st & status::ERRORS, status::ERR_ALE | status::ERR_ZC, "{st:#06x}");
        assert_eq!(st & status::DRDY, 0, "DRDY_2INT is clear");
        assert_eq!(chip.read(reg::data_msb(1)).expect("exists"), reg::data::ERR_AE);
        // INTB_DIS: STATUS still updates, INTB never asserts.
        let active = LdcConfig::default().config_active() | config::INTB_DIS;
        chip.write(reg::CONFIG, active, WAKE + 9.5 * d).expect("exists");
        assert!(run_to(&mut chip, WAKE + 12.0 * d, F).is_empty());
        assert_ne!(chip.read(reg::STATUS).expect("exists") & status::ERRORS, 0);
    }

    /// AN959 §2.1: reading STATUS clears UNREADCONVx; reading DATAx_MSB clears
    /// its own and latches the LSB that belongs to it (DS-A §7.5.3).
    #[test]
    fn status_and_msb_reads_clear_unreadconv() {
        let mut chip = configured(60e3);
        let d = chip.dwell_s(0, F_CLK);
        run_to(&mut chip, WAKE + 4.01 * d, F);
        let msb = chip.read(reg::data_msb(1)).expect("exists");
        // Channel 1's next result lands before its LSB is read.
        run_to(&mut chip, WAKE + 6.01 * d, [5.5e6; 4]);
        let lsb = chip.read(reg::data_lsb(1)).expect("exists");
        let s = ConversionSettings { f_ref_hz: 40e6, fin_divider: 1, offset: 0, rcount: 0x04D6 };
        let code = (u32::from(msb & 0x0FFF) << 16) | u32::from(lsb);
        let vp = amplitude_v(1, 60e3);
        let f = 4.7e6 * (1.0 + chip.shift_per_v()[1] * (vp - SHIFT_REFERENCE_V));
        assert_eq!(code, ideal_code(&s, f), "the LSB belongs to the MSB read");
        let st = chip.read(reg::STATUS).expect("exists");
        assert_eq!(st & 0x000F, status::unreadconv(0) | status::unreadconv(1) | status::unreadconv(2) | status::unreadconv(3));
        let st = chip.read(reg::STATUS).expect("exists");
        assert_eq!(st & 0x000F, 0, "the first STATUS read cleared every UNREADCONV");
        // Channels 2 and 3 land next; reading channel 2's MSB leaves only 3 unread.
        run_to(&mut chip, WAKE + 8.01 * d, F);
        chip.read(reg::data_msb(2)).expect("exists");
        assert_eq!(chip.read(reg::STATUS).expect("exists") & 0x000F, status::unreadconv(3));
    }

    /// AN959 §3.3: a dead coil in autoscan is a zero count with amplitude
    /// errors; the sensor watchdog belongs to single-channel mode.
    #[test]
    fn a_dead_coil_is_a_zero_count_in_autoscan_and_a_watchdog_alone() {
        let mut cfg = LdcConfig::default();
        cfg.error_config |= error_config::ZC_ERR2INT | error_config::AL_ERR2INT | error_config::WD_ERR2INT;
        let mut chip = configured_with(60e3, &cfg);
        chip.set_rp_ohm(2, 500.0);
        let d = chip.dwell_s(0, F_CLK);
        run_to(&mut chip, WAKE + 4.5 * d, F);
        let st = chip.read(reg::STATUS).expect("exists");
        assert_eq!(st >> status::ERR_CHAN_SHIFT, 2);
        assert_eq!(st & status::ERRORS, status::ERR_ZC | status::ERR_ALE, "{st:#06x}");
        let msb = chip.read(reg::data_msb(2)).expect("exists");
        assert_eq!(msb & 0x0FFF, 0);
        assert_eq!(msb & reg::data::ERR_WD, 0, "no watchdog in autoscan");
        // Single channel 2: the watchdog (and under-range) instead.
        chip.write(reg::MUX_CONFIG, 0x020D, 0.0).expect("exists");
        chip.write(reg::CONFIG, (2 << config::ACTIVE_CHAN_SHIFT) | LdcConfig::default().config_active(), 0.0).expect("exists");
        run_to(&mut chip, 1.0, F);
        let st = chip.read(reg::STATUS).expect("exists");
        assert_ne!(st & status::ERR_WD, 0, "{st:#06x}");
    }

    /// AN959 §3.2: ERR_OR means f_SENSOR above f_REF; between f_REF/4 and
    /// f_REF the code is only above 2²⁶ (a soft over-range).
    #[test]
    fn over_range_is_above_f_ref_and_soft_above_a_quarter() {
        let mut chip = configured(60e3);
        let d = chip.dwell_s(0, F_CLK);
        run_to(&mut chip, WAKE + 4.5 * d, [12e6, 45e6, 4.6e6, 4.6e6]);
        let soft = chip.read(reg::data_msb(0)).expect("exists");
        let lsb = chip.read(reg::data_lsb(0)).expect("exists");
        assert_eq!(soft & reg::data::ERR_OR, 0);
        assert!((u32::from(soft & 0x0FFF) << 16 | u32::from(lsb)) > 1 << 26);
        assert_ne!(chip.read(reg::data_msb(1)).expect("exists") & reg::data::ERR_OR, 0);
    }

    #[test]
    fn sleep_clears_results() {
        let mut chip = configured(60e3);
        run_to(&mut chip, 0.01, F);
        assert!(chip.sets_completed > 0);
        let cfg = LdcConfig::default().config_active();
        chip.write(reg::CONFIG, cfg | config::SLEEP_MODE_EN, 0.01).expect("exists");
        assert_eq!(chip.read(reg::data_msb(0)), Ok(0));
        assert_eq!(chip.read(reg::STATUS), Ok(0));
    }

    /// AN959 Table 2 note 4: amplitude flags come with valid data.
    #[test]
    fn amplitude_flags_follow_rp_and_leave_the_data_valid() {
        // IDRIVE 1 on 30 kΩ: about 0.8 V, oscillating but below 1.2 V.
        let mut chip = configured(30e3);
        assert!((0.6..1.2).contains(&amplitude_v(1, 30e3)));
        run_to(&mut chip, 0.01, F);
        let msb = chip.read(reg::data_msb(0)).expect("exists");
        assert_ne!(msb & reg::data::ERR_AE, 0, "{msb:#06x}");
        assert_eq!(msb & (reg::data::ERR_UR | reg::data::ERR_OR | reg::data::ERR_WD), 0);
        let lsb = chip.read(reg::data_lsb(0)).expect("exists");
        let code = (u32::from(msb & 0x0FFF) << 16) | u32::from(lsb);
        let f = code_frequency(code);
        assert!((f - 4.6e6).abs() < 4.6e6 * 1e-4, "{f}");
    }

    fn code_frequency(code: u32) -> f64 {
        f64::from(code) * 40e6 / (1u64 << 28) as f64
    }

    /// DS-A §8.1.5: a new IDRIVE shifts the code, by the channel's coefficient
    /// times the change of amplitude.
    #[test]
    fn changing_idrive_shifts_the_code_by_the_documented_amount() {
        let read0 = |idrive: u16| {
            let mut cfg = LdcConfig::default();
            cfg.channels[0].idrive = idrive;
            let mut chip = configured_with(60e3, &cfg);
            run_to(&mut chip, 0.01, F);
            let msb = chip.read(reg::data_msb(0)).expect("exists");
            let lsb = chip.read(reg::data_lsb(0)).expect("exists");
            (code_frequency((u32::from(msb & 0x0FFF) << 16) | u32::from(lsb)), chip.shift_per_v()[0])
        };
        let (f1, k) = read0(1);
        let (f2, _) = read0(2);
        let expected = 4.6e6 * k * (amplitude_v(2, 60e3) - amplitude_v(1, 60e3));
        let lsb = 40e6 / (1u64 << 28) as f64;
        assert!(((f2 - f1) - expected).abs() <= 2.0 * lsb, "shift {} Hz, expected {expected} Hz", f2 - f1);
        assert!(expected.abs() > 10.0 * lsb, "the shift is large enough to see: {expected} Hz");
    }

    #[test]
    fn automatic_amplitude_reports_init_idrive() {
        let mut chip = configured(60e3);
        let cfg = LdcConfig::default().config_active();
        chip.write(reg::CONFIG, cfg | config::SLEEP_MODE_EN, 0.0).expect("exists");
        let auto = (cfg & !(config::RP_OVERRIDE_EN | config::AUTO_AMP_DIS)) | config::SLEEP_MODE_EN;
        chip.write(reg::CONFIG, auto, 0.0).expect("exists");
        chip.write(reg::CONFIG, auto & !config::SLEEP_MODE_EN, 0.0).expect("exists");
        run_to(&mut chip, 0.02, F);
        let init = (chip.read(reg::drive_current(0)).expect("exists") >> 6) & 0x1F;
        let vp = amplitude_v(init, 60e3);
        assert!((1.2..=1.8).contains(&vp), "INIT_IDRIVE {init} gives {vp} V");
    }
}
