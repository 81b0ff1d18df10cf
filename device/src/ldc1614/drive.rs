//! Drive current (DS-A §8.1.5): the IDRIVE codes, the current each gives,
//! the amplitude that current makes on a tank, and the code a tank needs.
//!
//! The sensor's oscillation amplitude should sit in 1.2–1.8 V peak: above
//! 1.8 V the ESD clamps conduct and shift the frequency, below about 0.6 V the
//! oscillation may stop. The amplitude is Vp = 4·I·RP/π (DS-A eq. 12), so the
//! code that suits a tank follows from its parallel resistance RP. RP of an
//! LC tank whose loss is the coil's series resistance R is L/(R·C).

/// The amplitude a drive current is chosen for: the middle of DS-A's 1.2–1.8 V.
pub const TARGET_AMPLITUDE_V: f64 = 1.5;

/// The drive current of IDRIVE `code`, amperes. Codes 0, 18 and 31 are the
/// datasheet's (16 µA, 212 µA, 1563 µA; DS-A Table 42); the codes between are
/// interpolated geometrically between those anchors.
pub fn idrive_current_a(code: u16) -> f64 {
    let c = f64::from(code.min(31));
    let (lo, hi, c0, c1): (f64, f64, f64, f64) = if c <= 18.0 { (16e-6, 212e-6, 0.0, 18.0) } else { (212e-6, 1563e-6, 18.0, 31.0) };
    lo * (hi / lo).powf((c - c0) / (c1 - c0))
}

/// Sensor amplitude for IDRIVE `code` on a tank of parallel resistance `rp_ohm` (DS-A eq. 12), volts.
pub fn amplitude_v(code: u16, rp_ohm: f64) -> f64 {
    4.0 * idrive_current_a(code) * rp_ohm / std::f64::consts::PI
}

/// The code whose amplitude on `rp_ohm` is closest to [`TARGET_AMPLITUDE_V`]
/// (what the chip's own amplitude control settles on).
pub fn idrive_for_rp(rp_ohm: f64) -> u16 {
    let miss = |code: u16| (amplitude_v(code, rp_ohm) - TARGET_AMPLITUDE_V).abs();
    // 0..32 is never empty, so min_by always finds a code.
    (0..32u16).min_by(|&a, &b| miss(a).total_cmp(&miss(b))).unwrap_or(0)
}

/// The parallel resistance for which `code` gives exactly [`TARGET_AMPLITUDE_V`],
/// ohms: the RP that a calibrated code implies.
pub fn rp_for_idrive(code: u16) -> f64 {
    std::f64::consts::PI * TARGET_AMPLITUDE_V / (4.0 * idrive_current_a(code))
}

/// RP of a tank of inductance `l_h` and capacitance `c_f` whose loss is the
/// coil's series resistance `r_series_ohm` (RP = L/(R·C) = Q·ωL), ohms.
pub fn parallel_resistance_ohm(l_h: f64, c_f: f64, r_series_ohm: f64) -> f64 {
    l_h / (r_series_ohm * c_f)
}

/// The SETTLECOUNT a tank of inductance `l_h`, capacitance `c_f` and
/// parallel resistance `rp_ohm` needs at `f_ref_hz` (DS-A eq. 10), with its
/// Q = R_P · √(C/L) at its own frequency.
pub fn settlecount_for_tank(l_h: f64, c_f: f64, rp_ohm: f64, f_ref_hz: f64) -> u16 {
    let q = rp_ohm * (c_f / l_h).sqrt();
    let f_sensor = 1.0 / (std::f64::consts::TAU * (l_h * c_f).sqrt());
    super::config::settlecount_for(q, f_ref_hz, f_sensor)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_current_table_matches_ds_a_table_42_at_its_anchors() {
        assert!((idrive_current_a(0) - 16e-6).abs() < 1e-12);
        assert!((idrive_current_a(18) - 212e-6).abs() < 1e-12);
        assert!((idrive_current_a(31) - 1563e-6).abs() < 1e-12);
        assert!((1..32).all(|c| idrive_current_a(c) > idrive_current_a(c - 1)));
    }

    #[test]
    fn ds_a_table_42_code_18_covers_its_rp_range() {
        // Table 42: code 18 for RP 4.45–6.21 kΩ; the middle gives about 1.5 V.
        assert_eq!(idrive_for_rp(5.3e3), 18);
        for rp in [4.6e3, 6.0e3] {
            let v = amplitude_v(18, rp);
            assert!((1.2..=1.8).contains(&v), "{rp} Ω → {v} V");
        }
    }

    #[test]
    fn the_chosen_code_keeps_the_amplitude_in_range_and_rp_round_trips() {
        // Up to 78 kΩ: above it even code 0's 16 µA gives more than 1.8 V.
        for rp in [2e3, 8e3, 15.7e3, 30e3, 60e3, 78e3] {
            let code = idrive_for_rp(rp);
            let v = amplitude_v(code, rp);
            assert!((1.2..=1.8).contains(&v), "{rp} Ω: code {code} gives {v} V");
            assert_eq!(idrive_for_rp(rp_for_idrive(code)), code);
        }
    }

    #[test]
    fn parallel_resistance_is_q_times_omega_l() {
        // A coil like Seeed's Grove one: L 18.147 µH on 100 pF with Q = 36 at resonance.
        let (l, c, q): (f64, f64, f64) = (18.147e-6, 100e-12, 36.0);
        let w = 1.0 / (l * c).sqrt();
        let rp = parallel_resistance_ohm(l, c, w * l / q);
        assert!((rp - q * w * l).abs() < 1e-6 * rp);
        // DS-A's Q = RP·√(C/L).
        assert!((rp * (c / l).sqrt() - q).abs() < 1e-9);
    }
}
