//! The LDC1614's conversion of a tank frequency into a 28-bit code
//! (DS-A §7.6 eq. 6; device-facts.md §2–3).
//!
//! DATA = round(f_SENSOR / FIN_DIVIDER · 2²⁸ / f_REF) − OFFSET·2¹² plus
//! conversion noise: the TI LDC Tools resolution model, read as 1σ white
//! noise on f, res_Hz ≈ 25317 · f_REF[MHz] · (32·RCOUNT·FIN / (1.5·f[MHz]))^−1.0023.

use super::rng::SimRng;

/// The largest 28-bit code; the chip reports it for over-range.
pub const DATA_MAX: u32 = 0x0FFF_FFFF;

/// How one channel converts.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ConversionSettings {
    /// Reference clock of the channel, hertz (f_CLK / FREF_DIVIDER).
    pub f_ref_hz: f64,
    /// FIN_DIVIDER (1…15).
    pub fin_divider: u32,
    /// OFFSETx register.
    pub offset: u16,
    /// RCOUNTx register.
    pub rcount: u16,
}

/// Conversion noise, 1σ, hertz, from the TI resolution model.
pub fn resolution_hz(s: &ConversionSettings, f_sensor_hz: f64) -> f64 {
    let f_mhz = (f_sensor_hz * 1e-6).max(1e-6);
    let cycles = 32.0 * f64::from(s.rcount.max(1)) * f64::from(s.fin_divider.max(1)) / (1.5 * f_mhz);
    25_317.0 * s.f_ref_hz * 1e-6 * cycles.powf(-1.0023)
}

/// The code for a sensor frequency, noise-free.
pub fn ideal_code(s: &ConversionSettings, f_sensor_hz: f64) -> u32 {
    let code = f_sensor_hz / f64::from(s.fin_divider.max(1)) * (1u64 << 28) as f64 / s.f_ref_hz - f64::from(s.offset) * 4096.0;
    code.round().clamp(0.0, f64::from(DATA_MAX)) as u32
}

/// The code for a sensor frequency with conversion noise drawn from `rng`.
pub fn noisy_code(s: &ConversionSettings, f_sensor_hz: f64, rng: &mut SimRng) -> u32 {
    ideal_code(s, f_sensor_hz + resolution_hz(s, f_sensor_hz) * rng.normal())
}

/// The frequency a code stands for (eq. 6): FIN·f_REF·(DATA/2²⁸ + OFFSET/2¹⁶).
pub fn code_to_frequency(s: &ConversionSettings, code: u32) -> f64 {
    f64::from(s.fin_divider) * s.f_ref_hz * (f64::from(code) / (1u64 << 28) as f64 + f64::from(s.offset) / 65536.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    const S: ConversionSettings = ConversionSettings { f_ref_hz: 40e6, fin_divider: 1, offset: 0, rcount: 0xFFFF };

    #[test]
    fn matches_the_worked_example() {
        // device-facts.md §2: 5 µH with 100 pF → 7.118 MHz → 47 765 575 at f_REF = 40 MHz.
        // The exact quotient is 47 765 575.6: the table truncates, eq. 6 inverted rounds.
        let f = 1.0 / (std::f64::consts::TAU * (5e-6f64 * 100e-12).sqrt());
        assert_eq!(ideal_code(&S, f), 47_765_576);
        let back = code_to_frequency(&S, ideal_code(&S, f));
        assert!((back - f).abs() <= 40e6 / (1u64 << 28) as f64);
    }

    #[test]
    fn resolution_matches_the_tools_table() {
        // 2.5 Hz at 3.56 MHz and RCOUNT 65535; 40 Hz at RCOUNT 4096.
        assert!((resolution_hz(&S, 3.56e6) - 2.5).abs() < 0.1, "{}", resolution_hz(&S, 3.56e6));
        let s = ConversionSettings { rcount: 4096, ..S };
        assert!((resolution_hz(&s, 3.56e6) - 40.0).abs() < 2.0);
    }

    #[test]
    fn offset_and_clamping() {
        let s = ConversionSettings { offset: 0x1000, ..S };
        let f = 5e6;
        assert_eq!(ideal_code(&s, f), ideal_code(&S, f) - 0x1000 * 4096);
        assert_eq!(ideal_code(&S, 1e9), DATA_MAX);
        assert_eq!(ideal_code(&S, -1.0), 0);
    }
}
