//! The paper's orientation controller (Section IV-C, Eq. 14–16), pure.
//!
//! A rate controller on the antagonist pressure differences:
//! ΔṖ₂ = a_p (k_p e_u + k_d ė_u), ΔṖ₃ = a_p (k_p e_v + k_d ė_v), integrated
//! every tick, with e = setpoint − estimate of the whole joint's (u, v) and ė
//! the slope of a least-squares line through the last [`ControllerConfig::derivative_ticks`]
//! errors. Pressures follow Eq. 14: P = P_base + [−ΔP₃, ΔP₂, ΔP₃, −ΔP₂].
//!
//! Safety is part of the law, not left to callers:
//! - every pressure lies in [0, P_max] whatever the setpoint, estimate or gains;
//! - anti-windup: ΔP is clamped to what the pressure range can realise
//!   (|ΔP| ≤ min(P_base, P_max − P_base)), so a saturated joint recovers at once;
//! - a non-finite estimate or setpoint holds the pressures and says so;
//! - a session starts bumplessly from the measured pressures.

use std::collections::VecDeque;

use serde::{Deserialize, Serialize};

use crate::error::{ModelError, Result, finite, positive};
use crate::kinematics::Bend;

/// Gains and limits (defaults: the paper's 0 kg condition).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ControllerConfig {
    /// a_p: slope of ΔP against the rotation it produces, Pa/rad (0.084 MPa/rad).
    pub a_p_pa_per_rad: f64,
    /// P_base, Pa (0.2 MPa).
    pub p_base_pa: f64,
    /// k_p, 1/s (2).
    pub k_p_per_s: f64,
    /// k_d, dimensionless (0 at 0 kg, 0.1 at 9 kg).
    pub k_d: f64,
    /// Loop period, seconds (15 ms in the paper; down to 1 ms).
    pub period_s: f64,
    /// Highest pressure ever commanded, Pa (0.41 MPa).
    pub p_max_pa: f64,
    /// Ticks in the derivative's regression (10).
    pub derivative_ticks: usize,
}

impl Default for ControllerConfig {
    fn default() -> Self {
        ControllerConfig {
            a_p_pa_per_rad: 0.084e6,
            p_base_pa: 0.2e6,
            k_p_per_s: 2.0,
            k_d: 0.0,
            period_s: 0.015,
            p_max_pa: 0.41e6,
            derivative_ticks: 10,
        }
    }
}

impl ControllerConfig {
    /// Checks every field; the message names the first that is wrong.
    pub fn validate(&self) -> Result<()> {
        positive("a_p", self.a_p_pa_per_rad)?;
        positive("P_max", self.p_max_pa)?;
        finite("k_p", self.k_p_per_s)?;
        finite("k_d", self.k_d)?;
        finite("P_base", self.p_base_pa)?;
        // Upper bounds an order of magnitude or more above the paper's
        // (k_p 2 /s, k_d ≤ 0.1, a_p 0.084 MPa/rad): room to tune, none to
        // slam the regulators from rail to rail every tick.
        let bounded = |what: &'static str, value: f64, max: f64| {
            if (0.0..=max).contains(&value) { Ok(()) } else { Err(ModelError::OutOfRange { what, value, min: 0.0, max }) }
        };
        bounded("k_p (1/s)", self.k_p_per_s, Self::K_P_MAX_PER_S)?;
        bounded("k_d", self.k_d, Self::K_D_MAX)?;
        bounded("a_p (Pa/rad)", self.a_p_pa_per_rad, Self::A_P_MAX_PA_PER_RAD)?;
        if !(0.0..=self.p_max_pa).contains(&self.p_base_pa) {
            return Err(ModelError::OutOfRange { what: "P_base (Pa)", value: self.p_base_pa, min: 0.0, max: self.p_max_pa });
        }
        if !(0.001..=1.0).contains(&self.period_s) {
            return Err(ModelError::OutOfRange { what: "loop period (s)", value: self.period_s, min: 0.001, max: 1.0 });
        }
        if !(2..=1000).contains(&self.derivative_ticks) {
            return Err(ModelError::OutOfRange { what: "derivative ticks", value: self.derivative_ticks as f64, min: 2.0, max: 1000.0 });
        }
        Ok(())
    }

    /// Highest k_p accepted, 1/s.
    pub const K_P_MAX_PER_S: f64 = 50.0;
    /// Highest k_d accepted.
    pub const K_D_MAX: f64 = 5.0;
    /// Highest a_p accepted, Pa/rad.
    pub const A_P_MAX_PA_PER_RAD: f64 = 1.0e6;

    /// The largest |ΔP| the pressure range can realise around P_base.
    pub fn dp_limit_pa(&self) -> f64 {
        self.p_base_pa.min(self.p_max_pa - self.p_base_pa).max(0.0)
    }
}

/// What one tick decided.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ControlOutput {
    /// ΔP₂ (drives u), Pa.
    pub dp2_pa: f64,
    /// ΔP₃ (drives v), Pa.
    pub dp3_pa: f64,
    /// Bellows pressures P₁…P₄, Pa, each in [0, P_max].
    pub pressures_pa: [f64; 4],
    /// Errors (e_u, e_v), radians.
    pub error_rad: [f64; 2],
    /// Their regression slopes, rad/s.
    pub error_rate_rad_per_s: [f64; 2],
    /// ΔP₂ or ΔP₃ sat at its limit this tick.
    pub saturated: [bool; 2],
    /// The inputs were not finite: pressures held, nothing integrated.
    pub held: bool,
}

/// The controller's state.
#[derive(Debug, Clone)]
pub struct Controller {
    cfg: ControllerConfig,
    dp: [f64; 2],
    history: VecDeque<(f64, [f64; 2])>,
    last_t: Option<f64>,
}

impl Controller {
    /// A controller at ΔP = 0.
    pub fn new(cfg: ControllerConfig) -> Result<Self> {
        cfg.validate()?;
        Ok(Controller { cfg, dp: [0.0; 2], history: VecDeque::with_capacity(cfg.derivative_ticks), last_t: None })
    }

    /// Configuration.
    pub fn config(&self) -> &ControllerConfig {
        &self.cfg
    }

    /// Bumpless start: takes ΔP₂ and ΔP₃ from the measured pressures
    /// (ΔP₂ = (P₂ − P₄)/2, ΔP₃ = (P₃ − P₁)/2), so the first tick does not jump.
    pub fn start_from(&mut self, measured_pa: [f64; 4]) {
        let lim = self.cfg.dp_limit_pa();
        let half = |a: f64, b: f64| if a.is_finite() && b.is_finite() { ((a - b) / 2.0).clamp(-lim, lim) } else { 0.0 };
        self.dp = [half(measured_pa[1], measured_pa[3]), half(measured_pa[2], measured_pa[0])];
        self.history.clear();
        self.last_t = None;
    }

    /// Pressures for the present ΔP (Eq. 14), clamped to [0, P_max].
    pub fn pressures(&self) -> [f64; 4] {
        let b = self.cfg.p_base_pa;
        let [dp2, dp3] = self.dp;
        [b - dp3, b + dp2, b + dp3, b - dp2].map(|p| if p.is_finite() { p.clamp(0.0, self.cfg.p_max_pa) } else { 0.0 })
    }

    /// The slope of the least-squares line through the recent errors.
    fn error_rate(&self) -> [f64; 2] {
        let n = self.history.len() as f64;
        if self.history.len() < 2 {
            return [0.0; 2];
        }
        let mt = self.history.iter().map(|(t, _)| t).sum::<f64>() / n;
        let stt: f64 = self.history.iter().map(|(t, _)| (t - mt).powi(2)).sum();
        if stt <= 0.0 {
            return [0.0; 2];
        }
        let mut out = [0.0; 2];
        for (k, o) in out.iter_mut().enumerate() {
            let me = self.history.iter().map(|(_, e)| e[k]).sum::<f64>() / n;
            *o = self.history.iter().map(|(t, e)| (t - mt) * (e[k] - me)).sum::<f64>() / stt;
        }
        out
    }

    /// One tick at time `t_s` with the whole joint's setpoint and estimate.
    pub fn step(&mut self, t_s: f64, setpoint: Bend, estimate: Bend) -> ControlOutput {
        let inputs = [t_s, setpoint.u_rad, setpoint.v_rad, estimate.u_rad, estimate.v_rad];
        if inputs.iter().any(|v| !v.is_finite()) {
            return ControlOutput {
                dp2_pa: self.dp[0],
                dp3_pa: self.dp[1],
                pressures_pa: self.pressures(),
                error_rad: [f64::NAN; 2],
                error_rate_rad_per_s: [0.0; 2],
                saturated: [false; 2],
                held: true,
            };
        }
        let e = [setpoint.u_rad - estimate.u_rad, setpoint.v_rad - estimate.v_rad];
        self.history.push_back((t_s, e));
        while self.history.len() > self.cfg.derivative_ticks {
            self.history.pop_front();
        }
        let rate = self.error_rate();
        // The time step is the actual one (ticks may jitter), bounded to a few periods.
        let dt = self.last_t.map_or(self.cfg.period_s, |t| (t_s - t).clamp(0.0, 5.0 * self.cfg.period_s));
        self.last_t = Some(t_s);
        let lim = self.cfg.dp_limit_pa();
        let mut saturated = [false; 2];
        for k in 0..2 {
            let dp_dot = self.cfg.a_p_pa_per_rad * (self.cfg.k_p_per_s * e[k] + self.cfg.k_d * rate[k]);
            let next = self.dp[k] + dp_dot * dt;
            let next = if next.is_finite() { next } else { self.dp[k] };
            saturated[k] = next.abs() >= lim;
            self.dp[k] = next.clamp(-lim, lim);
        }
        ControlOutput {
            dp2_pa: self.dp[0],
            dp3_pa: self.dp[1],
            pressures_pa: self.pressures(),
            error_rad: e,
            error_rate_rad_per_s: rate,
            saturated,
            held: false,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn gains_are_bounded_above_and_the_error_names_the_bound() {
        for (set, says) in [
            (
                Box::new(|c: &mut ControllerConfig| c.k_p_per_s = 1e6) as Box<dyn Fn(&mut ControllerConfig)>,
                "k_p (1/s) is out of range: 1000000 (allowed 0 to 50)",
            ),
            (Box::new(|c: &mut ControllerConfig| c.k_d = 6.0), "k_d is out of range: 6 (allowed 0 to 5)"),
            (Box::new(|c: &mut ControllerConfig| c.a_p_pa_per_rad = 2e6), "a_p (Pa/rad) is out of range: 2000000 (allowed 0 to 1000000)"),
        ] {
            let mut c = ControllerConfig::default();
            set(&mut c);
            let e = c.validate().unwrap_err().to_string();
            assert_eq!(e, says);
        }
        let c = ControllerConfig { k_p_per_s: ControllerConfig::K_P_MAX_PER_S, ..Default::default() };
        c.validate().expect("the bound itself is allowed");
    }

    #[test]
    fn eq16_integrates_the_rate() {
        let mut c = Controller::new(ControllerConfig::default()).expect("defaults");
        // A constant 0.1 rad error in v over 67 ticks of 15 ms (the first integrates one
        // period too): ΔP₃ = a_p·k_p·e·t = 0.084e6·2·0.1·1.005 = 16.884 kPa.
        let mut out = None;
        for i in 0..=66 {
            out = Some(c.step(f64::from(i) * 0.015, Bend { u_rad: 0.0, v_rad: 0.1 }, Bend::STRAIGHT));
        }
        let o = out.expect("stepped");
        assert!((o.dp3_pa - 0.084e6 * 2.0 * 0.1 * 67.0 * 0.015).abs() < 1e-6, "{}", o.dp3_pa);
        assert_eq!(o.dp2_pa, 0.0);
        // Eq. 14: bellows 3 up, bellows 1 down.
        assert!((o.pressures_pa[2] - (0.2e6 + o.dp3_pa)).abs() < 1e-9 && (o.pressures_pa[0] - (0.2e6 - o.dp3_pa)).abs() < 1e-9);
    }

    #[test]
    fn the_derivative_is_the_regression_slope() {
        let cfg = ControllerConfig { k_d: 0.1, ..Default::default() };
        let mut c = Controller::new(cfg).expect("valid");
        let mut o = None;
        // e_u falling at 0.5 rad/s: the slope must come out as −0.5.
        for i in 0..12 {
            let t = f64::from(i) * 0.015;
            o = Some(c.step(t, Bend { u_rad: 1.0 - 0.5 * t, v_rad: 0.0 }, Bend::STRAIGHT));
        }
        assert!((o.expect("stepped").error_rate_rad_per_s[0] + 0.5).abs() < 1e-9);
    }

    #[test]
    fn anti_windup_and_bumpless_start() {
        let mut c = Controller::new(ControllerConfig::default()).expect("defaults");
        for i in 0..2000 {
            c.step(f64::from(i) * 0.015, Bend { u_rad: 0.0, v_rad: 3.0 }, Bend::STRAIGHT);
        }
        let o = c.step(30.0, Bend { u_rad: 0.0, v_rad: 3.0 }, Bend::STRAIGHT);
        assert!(o.saturated[1] && (o.dp3_pa - 0.2e6).abs() < 1e-9, "ΔP₃ sits at min(P_base, P_max − P_base)");
        // The error reverses: ΔP₃ leaves the limit on the next tick (no wound-up integrator).
        let o2 = c.step(30.015, Bend { u_rad: 0.0, v_rad: -1.0 }, Bend::STRAIGHT);
        assert!(o2.dp3_pa < o.dp3_pa);
        let mut c = Controller::new(ControllerConfig::default()).expect("defaults");
        c.start_from([0.15e6, 0.23e6, 0.25e6, 0.17e6]);
        assert_eq!(c.pressures(), [0.15e6, 0.23e6, 0.25e6, 0.17e6]);
    }

    #[test]
    fn garbage_holds_and_bad_configs_are_refused() {
        let mut c = Controller::new(ControllerConfig::default()).expect("defaults");
        c.start_from([0.2e6, 0.25e6, 0.2e6, 0.15e6]);
        let o = c.step(0.0, Bend { u_rad: f64::NAN, v_rad: 0.0 }, Bend::STRAIGHT);
        assert!(o.held && o.pressures_pa == [0.2e6, 0.25e6, 0.2e6, 0.15e6]);
        for bad in [
            ControllerConfig { period_s: 0.0005, ..Default::default() },
            ControllerConfig { p_base_pa: 0.5e6, ..Default::default() },
            ControllerConfig { k_p_per_s: -1.0, ..Default::default() },
            ControllerConfig { a_p_pa_per_rad: f64::NAN, ..Default::default() },
            ControllerConfig { derivative_ticks: 1, ..Default::default() },
        ] {
            assert!(Controller::new(bad).is_err(), "{bad:?}");
        }
    }

    proptest! {
        #[test]
        fn no_setpoint_or_gain_ever_leaves_the_pressure_limits(
            kp in 0.0f64..=ControllerConfig::K_P_MAX_PER_S, kd in 0.0f64..=ControllerConfig::K_D_MAX, base in 0.0f64..0.41e6, pmax in 0.05e6f64..1e6,
            sp in proptest::collection::vec((-1e3f64..1e3, -1e3f64..1e3), 1..50),
            est in proptest::collection::vec(prop_oneof![any::<f64>(), -10.0f64..10.0], 100),
        ) {
            let cfg = ControllerConfig { k_p_per_s: kp, k_d: kd, p_base_pa: base.min(pmax), p_max_pa: pmax, ..Default::default() };
            let mut c = Controller::new(cfg).expect("valid by construction");
            for (i, (u, v)) in sp.iter().enumerate() {
                let o = c.step(i as f64 * 0.015, Bend { u_rad: *u, v_rad: *v }, Bend { u_rad: est[i % 100], v_rad: est[(i + 7) % 100] });
                for p in o.pressures_pa {
                    prop_assert!((0.0..=pmax).contains(&p), "pressure {p} outside [0, {pmax}]");
                }
            }
        }
    }
}
