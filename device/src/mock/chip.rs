//! An emulated LDC1614: the register semantics the host driver meets on the
//! real part (DS-A §7–8; device-facts.md §1 "Behaviour the emulator must copy").
//!
//! - IDs and reset values; RESET_DEV; sleep on power-up.
//! - Leaving sleep starts conversions 16 384/f_INT later; entering sleep
//!   clears results and errors but keeps the configuration.
//! - Autoscan over channels 0–3 (or one channel), each dwell settle +
//!   conversion + switch delay from RCOUNT, SETTLECOUNT and f_REF; a set's
//!   results become visible together with DRDY.
//! - MSB-then-LSB latch: reading DATAx_MSB latches the LSB and clears
//!   UNREADCONVx; a new conversion overwrites an unread one.
//! - Sensor amplitude from the drive current and each coil's RP
//!   (V_p = 4·I·R_P/π, eq. 12): ERR_AHE/ERR_ALE outside 1.2–1.8 V, no
//!   oscillation below 0.6 V (code 0, watchdog); with RP_OVERRIDE_EN = 0 the
//!   chip picks INIT_IDRIVE itself. Errors reach DATAx_MSB per ERROR_CONFIG.
//! - Frequency noise from the TI resolution model.

use bellows_model::sim::ldc::{ConversionSettings, DATA_MAX, ideal_code, resolution_hz};
use bellows_model::sim::rng::SimRng;

use crate::ldc1614::registers::{self as reg, config, error_config, mux_config, status};

/// The internal oscillator's typical frequency, hertz (timing of wake-up and watchdogs).
pub const F_INT_HZ: f64 = 43.4e6;

/// IDRIVE code → drive current, amperes. Codes 0, 18 and 31 are the
/// datasheet's (16 µA, 212 µA, 1563 µA; device-facts.md §2); the codes in
/// between are interpolated geometrically between those anchors.
pub fn idrive_current_a(code: u16) -> f64 {
    let c = f64::from(code.min(31));
    let (lo, hi, c0, c1): (f64, f64, f64, f64) = if c <= 18.0 { (16e-6, 212e-6, 0.0, 18.0) } else { (212e-6, 1563e-6, 18.0, 31.0) };
    lo * (hi / lo).powf((c - c0) / (c1 - c0))
}

/// One channel's latest conversion, before it is read.
#[derive(Debug, Clone, Copy, Default)]
struct Conversion {
    code: u32,
    ur: bool,
    or: bool,
    wd: bool,
    ahe: bool,
    ale: bool,
}

/// The chip's state.
#[derive(Debug, Clone)]
pub struct EmulatedLdc {
    regs: [u16; 128],
    shadow: [Conversion; 4],
    latched_lsb: [u16; 4],
    status: u16,
    /// When conversions (re)start after leaving sleep, seconds.
    active_from_s: Option<f64>,
    /// End of the conversion set in progress, seconds.
    next_set_s: f64,
    /// Parallel resistance of each tank, ohms.
    rp_ohm: [f64; 4],
    /// Whether conversion noise is added.
    pub noise: bool,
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
        let mut chip = EmulatedLdc {
            regs: [0; 128],
            shadow: [Conversion::default(); 4],
            latched_lsb: [0; 4],
            status: 0,
            active_from_s: None,
            next_set_s: 0.0,
            rp_ohm,
            noise: true,
            rng: SimRng::new(seed),
            sets_completed: 0,
        };
        chip.reset();
        chip
    }

    fn reset(&mut self) {
        for a in 0..128u8 {
            self.regs[usize::from(a)] = reg::reset_value(a);
        }
        self.shadow = [Conversion::default(); 4];
        self.latched_lsb = [0; 4];
        self.status = 0;
        self.active_from_s = None;
    }

    /// Changes a tank's parallel resistance (a broken or shorted coil).
    pub fn set_rp_ohm(&mut self, ch: usize, rp: f64) {
        if let Some(slot) = self.rp_ohm.get_mut(ch) {
            *slot = rp;
        }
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

    fn active_channels(&self) -> Vec<usize> {
        let mux = self.regs[usize::from(reg::MUX_CONFIG)];
        if mux & mux_config::AUTOSCAN_EN != 0 {
            match (mux >> mux_config::RR_SEQUENCE_SHIFT) & 0b11 {
                0b01 => vec![0, 1, 2],
                0b10 => vec![0, 1, 2, 3],
                _ => vec![0, 1],
            }
        } else {
            vec![usize::from(self.regs[usize::from(reg::CONFIG)] >> config::ACTIVE_CHAN_SHIFT)]
        }
    }

    /// Duration of one conversion set, seconds.
    pub fn set_period_s(&self, f_clk_hz: f64) -> f64 {
        let chans = self.active_channels();
        let single = chans.len() == 1;
        chans
            .iter()
            .map(|&ch| {
                let s = self.settings(ch, f_clk_hz);
                let conversion = (16.0 * f64::from(s.rcount) + 4.0) / s.f_ref_hz;
                if single {
                    // Continuous conversion: no re-settling between results.
                    conversion
                } else {
                    let sc = self.regs[usize::from(reg::settlecount(ch))];
                    let settle = if sc <= 1 { 32.0 } else { 16.0 * f64::from(sc) } / s.f_ref_hz;
                    settle + conversion + 692e-9 + 5.0 / s.f_ref_hz
                }
            })
            .sum()
    }

    /// Drive current of a channel now, and whether the chip chose it.
    fn drive_code(&self, ch: usize) -> u16 {
        let cfg = self.regs[usize::from(reg::CONFIG)];
        if cfg & config::RP_OVERRIDE_EN != 0 { self.regs[usize::from(reg::drive_current(ch))] >> 11 } else { self.auto_idrive(ch) }
    }

    /// The code automatic amplitude control settles on: closest to 1.5 V.
    fn auto_idrive(&self, ch: usize) -> u16 {
        let rp = self.rp_ohm[ch];
        (0..32u16)
            .min_by(|&a, &b| {
                let va = (4.0 * idrive_current_a(a) * rp / std::f64::consts::PI - 1.5).abs();
                let vb = (4.0 * idrive_current_a(b) * rp / std::f64::consts::PI - 1.5).abs();
                va.total_cmp(&vb)
            })
            .unwrap_or(0)
    }

    /// Runs every conversion set due by `now_s`. `frequencies_hz` gives the
    /// four tank frequencies at a time (called once per completed set).
    pub fn advance(&mut self, now_s: f64, f_clk_hz: f64, mut frequencies_hz: impl FnMut(f64) -> [f64; 4]) {
        let Some(start) = self.active_from_s else { return };
        if self.sleeping() || now_s < start {
            return;
        }
        let period = self.set_period_s(f_clk_hz).max(1e-6);
        if self.next_set_s < start {
            self.next_set_s = start + period;
        }
        // A host far behind loses data anyway; do not emulate thousands of sets at once.
        if now_s - self.next_set_s > 1000.0 * period {
            self.next_set_s = now_s - period;
        }
        while self.next_set_s <= now_s {
            let t = self.next_set_s;
            let f = frequencies_hz(t);
            self.convert_set(&f, f_clk_hz);
            self.next_set_s += period;
        }
    }

    /// Completes one conversion set now, whatever the timing registers say
    /// (the bridge's stress mode, which ignores I²C and conversion time).
    pub fn force_set(&mut self, now_s: f64, f_clk_hz: f64, f: [f64; 4]) {
        if self.sleeping() || self.active_from_s.is_none_or(|t| now_s < t) {
            return;
        }
        self.convert_set(&f, f_clk_hz);
    }

    fn convert_set(&mut self, f: &[f64; 4], f_clk_hz: f64) {
        let cfg = self.regs[usize::from(reg::CONFIG)];
        let auto_amp = cfg & config::AUTO_AMP_DIS == 0;
        let mut first_error: Option<(usize, u16)> = None;
        for ch in self.active_channels() {
            let s = self.settings(ch, f_clk_hz);
            let code_i = self.drive_code(ch);
            if auto_amp && cfg & config::RP_OVERRIDE_EN == 0 {
                // INIT_IDRIVE [10:6] reports the automatically chosen code.
                let r = &mut self.regs[usize::from(reg::drive_current(ch))];
                *r = (*r & !(0x1F << 6)) | (code_i << 6);
            }
            let vp = 4.0 * idrive_current_a(code_i) * self.rp_ohm[ch] / std::f64::consts::PI;
            let mut c = Conversion { ahe: vp > 1.8, ale: vp < 1.2, ..Default::default() };
            let f_in = f[ch] / f64::from(s.fin_divider);
            if vp < 0.6 || !f[ch].is_finite() || f[ch] <= 0.0 {
                // No oscillation: zero count and the sensor watchdog.
                c.code = 0;
                c.ur = true;
                c.wd = true;
            } else {
                let noisy = if self.noise { f[ch] + resolution_hz(&s, f[ch]) * self.rng.normal() } else { f[ch] };
                let raw = noisy / f64::from(s.fin_divider) * (1u64 << 28) as f64 / s.f_ref_hz - f64::from(s.offset) * 4096.0;
                c.code = ideal_code(&s, noisy);
                c.or = raw >= f64::from(DATA_MAX) || f_in >= s.f_ref_hz / 4.0;
                c.ur = raw <= 0.0;
            }
            let bits = [
                (c.ur, status::ERR_UR),
                (c.or, status::ERR_OR),
                (c.wd, status::ERR_WD),
                (c.ahe, status::ERR_AHE),
                (c.ale, status::ERR_ALE),
            ]
            .iter()
            .filter(|(on, _)| *on)
            .fold(0, |acc, (_, b)| acc | b);
            if bits != 0 && first_error.is_none() {
                first_error = Some((ch, bits));
            }
            self.shadow[ch] = c;
            self.status |= status::unreadconv(ch);
        }
        // STATUS holds the first error until it is read.
        if let Some((ch, bits)) = first_error
            && self.status & status::ERRORS == 0
        {
            self.status = (self.status & !(0b11 << status::ERR_CHAN_SHIFT)) | ((ch as u16) << status::ERR_CHAN_SHIFT) | bits;
        }
        self.status |= status::DRDY;
        self.sets_completed += 1;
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
                    self.active_from_s = Some(now_s + 16_384.0 / F_INT_HZ);
                    self.next_set_s = 0.0;
                } else if !was_sleeping && sleeping {
                    // Sleep keeps the configuration but clears results and errors.
                    self.shadow = [Conversion::default(); 4];
                    self.latched_lsb = [0; 4];
                    self.status = 0;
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
                    self.status &= !status::unreadconv(ch);
                    msb
                } else {
                    // The LSB belongs to the last MSB read, not to the newest conversion.
                    self.latched_lsb[ch]
                }
            }
            reg::STATUS => {
                let s = self.status;
                // Reading STATUS clears the error bits, ERR_CHAN and DRDY.
                self.status &= !(status::ERRORS | (0b11 << status::ERR_CHAN_SHIFT) | status::DRDY);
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

    fn configured(rp: f64) -> EmulatedLdc {
        let mut chip = EmulatedLdc::new([rp; 4], 1);
        chip.noise = false;
        for (a, v) in LdcConfig::default().register_writes().expect("valid") {
            chip.write(a, v, 0.0).expect("exists");
        }
        chip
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

    #[test]
    fn conversions_start_after_wake_up_and_latch_msb_then_lsb() {
        let mut chip = configured(60e3);
        let f = [4.6e6, 4.7e6, 4.8e6, 4.9e6];
        let period = chip.set_period_s(F_CLK);
        // Nothing before the 16 384/f_INT wake-up.
        chip.advance(16_000.0 / F_INT_HZ, F_CLK, |_| f);
        assert_eq!(chip.sets_completed, 0);
        chip.advance(16_384.0 / F_INT_HZ + period * 1.01, F_CLK, |_| f);
        assert_eq!(chip.sets_completed, 1);
        let st = chip.read(reg::STATUS).expect("exists");
        assert_eq!(st & 0x000F, 0x000F, "all UNREADCONV set");
        assert!(st & status::DRDY != 0);
        let msb = chip.read(reg::data_msb(1)).expect("exists");
        // A newer conversion must not change the LSB that belongs to that MSB.
        chip.advance(16_384.0 / F_INT_HZ + period * 2.01, F_CLK, |_| [5.5e6; 4]);
        let lsb = chip.read(reg::data_lsb(1)).expect("exists");
        let code = (u32::from(msb & 0x0FFF) << 16) | u32::from(lsb);
        let s = ConversionSettings { f_ref_hz: 40e6, fin_divider: 1, offset: 0, rcount: 0x04D6 };
        assert_eq!(code, ideal_code(&s, 4.7e6));
        assert_eq!(msb & 0xF000, 0, "no error bits");
        // The second set marked channel 1 unread again, though its MSB was read after the first.
        let st = chip.read(reg::STATUS).expect("exists");
        assert_eq!(st & status::unreadconv(1), status::unreadconv(1));
    }

    #[test]
    fn sleep_clears_results() {
        let mut chip = configured(60e3);
        chip.advance(0.01, F_CLK, |_| [4.6e6; 4]);
        assert!(chip.sets_completed > 0);
        let cfg = LdcConfig::default().config_active();
        chip.write(reg::CONFIG, cfg | config::SLEEP_MODE_EN, 0.01).expect("exists");
        assert_eq!(chip.read(reg::data_msb(0)), Ok(0));
        assert_eq!(chip.read(reg::STATUS), Ok(0));
    }

    #[test]
    fn amplitude_flags_follow_rp_and_error_config() {
        // IDRIVE 1 on a 500 Ω tank: far below 0.6 V, no oscillation.
        let mut chip = configured(500.0);
        chip.advance(0.01, F_CLK, |_| [4.6e6; 4]);
        let st = chip.read(reg::STATUS).expect("exists");
        assert!(st & status::ERR_WD != 0 && st & status::ERR_ALE != 0, "{st:#06x}");
        let msb = chip.read(reg::data_msb(0)).expect("exists");
        assert!(msb & reg::data::ERR_UR != 0 && msb & reg::data::ERR_WD != 0 && msb & reg::data::ERR_AE != 0, "{msb:#06x}");
        // With ERROR_CONFIG = 0 the same errors stay out of the data.
        chip.write(reg::ERROR_CONFIG, 0, 0.01).expect("exists");
        chip.advance(0.02, F_CLK, |_| [4.6e6; 4]);
        assert_eq!(chip.read(reg::data_msb(0)).expect("exists") & 0xF000, 0);
    }

    #[test]
    fn automatic_amplitude_reports_init_idrive() {
        let mut chip = configured(60e3);
        let cfg = LdcConfig::default().config_active();
        chip.write(reg::CONFIG, cfg | config::SLEEP_MODE_EN, 0.0).expect("exists");
        let auto = (cfg & !(config::RP_OVERRIDE_EN | config::AUTO_AMP_DIS)) | config::SLEEP_MODE_EN;
        chip.write(reg::CONFIG, auto, 0.0).expect("exists");
        chip.write(reg::CONFIG, auto & !config::SLEEP_MODE_EN, 0.0).expect("exists");
        chip.advance(0.02, F_CLK, |_| [4.6e6; 4]);
        let init = (chip.read(reg::drive_current(0)).expect("exists") >> 6) & 0x1F;
        let vp = 4.0 * idrive_current_a(init) * 60e3 / std::f64::consts::PI;
        assert!((1.2..=1.8).contains(&vp), "INIT_IDRIVE {init} gives {vp} V");
    }

    #[test]
    fn idrive_table_anchors() {
        assert!((idrive_current_a(0) - 16e-6).abs() < 1e-12);
        assert!((idrive_current_a(18) - 212e-6).abs() < 1e-12);
        assert!((idrive_current_a(31) - 1563e-6).abs() < 1e-12);
        assert!(idrive_current_a(10) > idrive_current_a(9));
    }
}
