//! The simulated joint's mechanics: an elastic rod whose local curvature
//! follows the local bending moment.
//!
//! The cable is discretised into segments of constant curvature (by default
//! two per convolution). The static curvature of segment i is
//! κ*_i = M_i / EI, where M_i, in the segment's own frame, is
//! - the bellows' moment A·b·[(P2 − P4), (P3 − P1)], uniform along the joint
//!   because every cross-section carries the same bellows forces, plus
//! - the moment about the segment's midpoint of every load beyond it: the
//!   rod's own weight, the distal plate, the arm and the payload under gravity
//!   (the joint hangs upside down, Fig. 8, so gravity is +z of the base), and
//!   an optional lateral tip force.
//!
//! The loads' lever arms change along the joint, so the curvature is not
//! uniform, and the two halves bend differently: the effect the estimator's
//! constant-curvature halves only approximate. Dynamics are a modal
//! approximation: every segment's curvature follows its static value through
//! the joint's first bending mode, κ̈ = ω_n²(κ* − κ) − 2ζω_n κ̇, with ω_n from
//! the stiffness and the inertia of what the joint carries.

use nalgebra::{Point3, Vector3};

use super::memory::{Memory, MemoryParams};
use crate::error::{ModelError, Result, finite, positive};
use crate::kinematics::{Bend, Frame, section_frame};

/// Mechanical parameters of the simulated joint (defaults and reasons in docs/simulator.md).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RodParams {
    /// Cable length h, metres.
    pub length_m: f64,
    /// Bellows offset b, metres.
    pub bellows_offset_m: f64,
    /// Segments of constant curvature along the cable.
    pub segments: usize,
    /// Effective pressurised area of one bellows, m².
    pub bellows_area_m2: f64,
    /// Bending stiffness EI, N·m²; `None` derives it from `rad_per_pa`.
    pub bending_stiffness_n_m2: Option<f64>,
    /// Target static bend of the unloaded joint per pascal of ΔP (1/a_p), rad/Pa.
    pub rad_per_pa: f64,
    /// Damping ratio of the first bending mode.
    pub damping_ratio: f64,
    /// Mass of the bellows and cable, spread along the joint, kg.
    pub rod_mass_kg: f64,
    /// Mass of the distal plate and IMU, kg.
    pub plate_mass_kg: f64,
    /// Length of the arm on the distal plate, metres.
    pub arm_length_m: f64,
    /// Mass of the arm, kg (uniform along it).
    pub arm_mass_kg: f64,
    /// Payload at the end of the arm, kg.
    pub payload_kg: f64,
    /// Gravitational acceleration along +z of the base (joint upside down), m/s².
    pub gravity_m_s2: f64,
    /// Force at the distal plate, in base coordinates, newtons.
    pub tip_force_n: [f64; 3],
    /// Range of the whole joint's bend, radians.
    pub max_bend_rad: f64,
    /// The material's hysteresis and creep ([`super::memory`]).
    #[serde(default)]
    pub memory: MemoryParams,
}

impl Default for RodParams {
    fn default() -> Self {
        RodParams {
            length_m: 0.197,
            bellows_offset_m: 0.049,
            segments: 52,
            bellows_area_m2: std::f64::consts::FRAC_PI_4 * 0.058 * 0.058,
            bending_stiffness_n_m2: None,
            rad_per_pa: 1.0 / 0.084e6,
            damping_ratio: 0.35,
            rod_mass_kg: 0.4,
            plate_mass_kg: 0.25,
            arm_length_m: 0.38,
            arm_mass_kg: 0.6,
            payload_kg: 0.0,
            gravity_m_s2: 9.81,
            tip_force_n: [0.0; 3],
            max_bend_rad: std::f64::consts::FRAC_PI_2,
            memory: MemoryParams::default(),
        }
    }
}

impl RodParams {
    /// Checks every field.
    pub fn validate(&self) -> Result<()> {
        positive("rod length", self.length_m)?;
        positive("bellows offset", self.bellows_offset_m)?;
        positive("bellows area", self.bellows_area_m2)?;
        positive("rad per pascal", self.rad_per_pa)?;
        positive("damping ratio", self.damping_ratio)?;
        positive("maximum bend", self.max_bend_rad)?;
        if let Some(ei) = self.bending_stiffness_n_m2 {
            positive("bending stiffness", ei)?;
        }
        for (what, v) in [
            ("rod mass", self.rod_mass_kg),
            ("plate mass", self.plate_mass_kg),
            ("arm length", self.arm_length_m),
            ("arm mass", self.arm_mass_kg),
            ("payload", self.payload_kg),
            ("gravity", self.gravity_m_s2),
        ] {
            finite(what, v)?;
            if v < 0.0 {
                return Err(ModelError::OutOfRange { what, value: v, min: 0.0, max: f64::INFINITY });
            }
        }
        for f in self.tip_force_n {
            finite("tip force", f)?;
        }
        if self.segments < 2 {
            return Err(ModelError::Geometry("the rod needs at least 2 segments".into()));
        }
        self.memory.validate()
    }

    /// The rod of a perfectly elastic material: no hysteresis, no creep.
    pub fn elastic(self) -> Self {
        RodParams { memory: MemoryParams::NONE, ..self }
    }
}

/// The rod's state: the curvature of each segment and its rate.
#[derive(Debug, Clone)]
pub struct Rod {
    params: RodParams,
    /// EI actually used, N·m².
    stiffness: f64,
    /// Curvature (κx, κy) of each segment in its own frame, rad/m.
    kappa: Vec<[f64; 2]>,
    /// dκ/dt, rad/(m·s).
    kappa_rate: Vec<[f64; 2]>,
    /// Natural angular frequency of the first bending mode, rad/s.
    omega_n: f64,
    /// The material's hysteresis and creep state, per segment.
    memory: Memory,
    /// The plate's frame on the shape the last step started from (computed
    /// by the step anyway, and what an IMU's history needs).
    start_tip: Frame,
}

/// A point load: where it acts (in the tip frame, or per segment) and its force.
struct Load {
    point: Point3<f64>,
    force: Vector3<f64>,
}

impl Rod {
    /// A straight rod at rest. If the stiffness is not given, it is solved so
    /// that the joint as configured *without payload* has the static slope
    /// `rad_per_pa` (the paper's a_p was measured with the arm on, 0 kg).
    pub fn new(params: RodParams) -> Result<Self> {
        params.validate()?;
        let n = params.segments;
        let memory = Memory::new(params.memory, n, params.length_m)?;
        let mut rod = Rod {
            stiffness: 1.0,
            kappa: vec![[0.0; 2]; n],
            kappa_rate: vec![[0.0; 2]; n],
            omega_n: 1.0,
            params,
            memory,
            start_tip: Frame::identity(),
        };
        rod.stiffness = match rod.params.bending_stiffness_n_m2 {
            Some(ei) => ei,
            None => rod.solve_stiffness()?,
        };
        rod.update_modal();
        Ok(rod)
    }

    /// Parameters.
    pub fn params(&self) -> &RodParams {
        &self.params
    }

    /// Bending stiffness in use, N·m².
    pub fn stiffness_n_m2(&self) -> f64 {
        self.stiffness
    }

    /// Changes the payload (kg) while running.
    pub fn set_payload_kg(&mut self, kg: f64) -> Result<()> {
        finite("payload", kg)?;
        if kg < 0.0 {
            return Err(ModelError::OutOfRange { what: "payload (kg)", value: kg, min: 0.0, max: f64::INFINITY });
        }
        self.params.payload_kg = kg;
        self.update_modal();
        Ok(())
    }

    /// Changes the force at the distal plate (base coordinates, newtons).
    pub fn set_tip_force_n(&mut self, force: [f64; 3]) -> Result<()> {
        for f in force {
            finite("tip force", f)?;
        }
        self.params.tip_force_n = force;
        Ok(())
    }

    fn ds(&self) -> f64 {
        self.params.length_m / self.params.segments as f64
    }

    /// The bend of segment i as a rotation vector.
    fn segment_bend(&self, i: usize) -> Bend {
        let ds = self.ds();
        Bend { u_rad: self.kappa[i][0] * ds, v_rad: self.kappa[i][1] * ds }
    }

    /// Frames of the n + 1 segment boundaries, base first.
    pub fn node_frames(&self) -> Vec<Frame> {
        let ds = self.ds();
        let mut frames = Vec::with_capacity(self.kappa.len() + 1);
        let mut f = Frame::identity();
        frames.push(f);
        for i in 0..self.kappa.len() {
            f *= section_frame(self.segment_bend(i), ds);
            frames.push(f);
        }
        frames
    }

    /// The frame at arc length `s_m` along the cable, given the node frames.
    pub fn frame_at(&self, nodes: &[Frame], s_m: f64) -> Frame {
        let ds = self.ds();
        let n = self.kappa.len();
        let i = ((s_m / ds).floor().max(0.0) as usize).min(n - 1);
        let t = s_m - i as f64 * ds;
        nodes[i] * section_frame(self.segment_bend(i).scaled(t / ds), t)
    }

    /// The plate's frame on the shape the last step started from.
    pub fn start_tip_frame(&self) -> Frame {
        self.start_tip
    }

    /// Frame of the distal plate.
    pub fn tip_frame(&self) -> Frame {
        self.node_frames().last().copied().unwrap_or_else(Frame::identity)
    }

    /// The frame at each segment's midpoint, given the node frames.
    fn mid_frames(&self, nodes: &[Frame]) -> Vec<Frame> {
        let half = 0.5 * self.ds();
        nodes
            .iter()
            .take(self.kappa.len())
            .enumerate()
            .map(|(i, node)| node * section_frame(self.segment_bend(i).scaled(0.5), half))
            .collect()
    }

    fn loads(&self, tip: &Frame, mids: &[Frame]) -> Vec<Load> {
        let p = &self.params;
        let g = Vector3::new(0.0, 0.0, p.gravity_m_s2);
        let mut loads = vec![
            Load { point: tip * Point3::origin(), force: p.plate_mass_kg * g + Vector3::from(p.tip_force_n) },
            Load { point: tip * Point3::new(0.0, 0.0, 0.5 * p.arm_length_m), force: p.arm_mass_kg * g },
            Load { point: tip * Point3::new(0.0, 0.0, p.arm_length_m), force: p.payload_kg * g },
        ];
        let seg_mass = p.rod_mass_kg / self.kappa.len() as f64;
        for mid in mids {
            loads.push(Load { point: mid * Point3::origin(), force: seg_mass * g });
        }
        loads
    }

    /// The static curvature of every segment for the present shape.
    /// The static curvature of every segment for the present shape, and the
    /// plate's frame on that shape.
    fn static_curvature(&self, pressures_pa: [f64; 4]) -> (Vec<[f64; 2]>, Frame) {
        let p = &self.params;
        let nodes = self.node_frames();
        let tip = *nodes.last().unwrap_or(&Frame::identity());
        let mids = self.mid_frames(&nodes);
        let loads = self.loads(&tip, &mids);
        let ab = p.bellows_area_m2 * p.bellows_offset_m;
        let m_pressure = [ab * (pressures_pa[1] - pressures_pa[3]), ab * (pressures_pa[2] - pressures_pa[0])];
        let n = self.kappa.len();
        // The moment about a point q of loads (p_k, F_k) is Σ p_k × F_k − q × Σ F_k,
        // so running sums from the tip make every segment's moment O(1).
        // Beyond segment i's midpoint: the three tip loads and segments i+1….
        let mut beyond_pxf = vec![Vector3::zeros(); n];
        let mut beyond_f = vec![Vector3::zeros(); n];
        let (mut pxf, mut f) =
            loads.iter().take(3).fold((Vector3::zeros(), Vector3::zeros()), |(a, b), l| (a + l.point.coords.cross(&l.force), b + l.force));
        for i in (0..n).rev() {
            beyond_pxf[i] = pxf;
            beyond_f[i] = f;
            let own = &loads[3 + i];
            pxf += own.point.coords.cross(&own.force);
            f += own.force;
        }
        let mut out = vec![[0.0; 2]; n];
        for (i, mid) in mids.iter().enumerate() {
            let here = mid * Point3::origin();
            let m = beyond_pxf[i] - here.coords.cross(&beyond_f[i]);
            let local = mid.rotation.inverse() * m;
            out[i] = [(m_pressure[0] + local.x) / self.stiffness, (m_pressure[1] + local.y) / self.stiffness];
        }
        (out, tip)
    }

    fn update_modal(&mut self) {
        let p = &self.params;
        let h = p.length_m;
        // Rigid-body inertia about the joint's middle, where a bending joint pivots.
        let arm_c = 0.5 * h + 0.5 * p.arm_length_m;
        let inertia = p.plate_mass_kg * (0.5 * h).powi(2)
            + p.arm_mass_kg * (arm_c * arm_c + p.arm_length_m.powi(2) / 12.0)
            + p.payload_kg * (0.5 * h + p.arm_length_m).powi(2)
            + p.rod_mass_kg * h * h / 12.0;
        // Restoring stiffness: elastic plus the pendulum effect of hanging loads.
        let gravity = p.gravity_m_s2 * (p.plate_mass_kg * 0.5 * h + p.arm_mass_kg * arm_c + p.payload_kg * (0.5 * h + p.arm_length_m));
        let k = self.stiffness / h + gravity;
        self.omega_n = (k / inertia.max(1e-6)).sqrt();
    }

    /// Advances the rod by `dt_s` under the given bellows pressures (gauge, Pa).
    pub fn step(&mut self, dt_s: f64, pressures_pa: [f64; 4]) {
        let (elastic, tip) = self.static_curvature(pressures_pa);
        self.start_tip = tip;
        let target = self.memory.apply(&elastic, Some(dt_s));
        let (w, z) = (self.omega_n, self.params.damping_ratio);
        // Semi-implicit Euler, sub-stepped to keep ω_n·dt ≤ 0.05.
        let steps = ((w * dt_s / 0.05).ceil() as usize).max(1);
        let h = dt_s / steps as f64;
        for _ in 0..steps {
            for ((t, k), r) in target.iter().zip(self.kappa.iter_mut()).zip(self.kappa_rate.iter_mut()) {
                for ((tc, kc), rc) in t.iter().zip(k.iter_mut()).zip(r.iter_mut()) {
                    let acc = w * w * (tc - *kc) - 2.0 * z * w * *rc;
                    *rc += h * acc;
                    *kc += h * *rc;
                }
            }
        }
        self.enforce_range();
    }

    /// The joint's end stops: a whole-joint bend past the range is scaled back
    /// and its rate stopped.
    fn enforce_range(&mut self) {
        let (sum_x, sum_y) = self.kappa.iter().fold((0.0, 0.0), |(a, b), k| (a + k[0], b + k[1]));
        let total = (sum_x * sum_x + sum_y * sum_y).sqrt() * self.ds();
        if total > self.params.max_bend_rad {
            let s = self.params.max_bend_rad / total;
            for (k, r) in self.kappa.iter_mut().zip(self.kappa_rate.iter_mut()) {
                *k = [k[0] * s, k[1] * s];
                *r = [0.0, 0.0];
            }
        }
    }

    /// Solves the static shape under constant pressures (fixed-point
    /// iteration), as a joint left long enough: its creep has arrived, and its
    /// hysteresis remembers where it came from.
    pub fn settle(&mut self, pressures_pa: [f64; 4]) -> Result<()> {
        for _ in 0..500 {
            let (elastic, _) = self.static_curvature(pressures_pa);
            let target = self.memory.peek(&elastic, None);
            let mut change: f64 = 0.0;
            for (k, t) in self.kappa.iter_mut().zip(&target) {
                for c in 0..2 {
                    let next = 0.5 * k[c] + 0.5 * t[c];
                    change = change.max((next - k[c]).abs());
                    k[c] = next;
                }
            }
            self.enforce_range();
            if change < 1e-12 {
                self.kappa_rate.iter_mut().for_each(|r| *r = [0.0, 0.0]);
                let (elastic, tip) = self.static_curvature(pressures_pa);
                self.memory.apply(&elastic, None);
                self.start_tip = tip;
                return Ok(());
            }
        }
        Err(ModelError::NoConvergence { what: "static rod shape", evaluations: 500, last_change: f64::NAN })
    }

    /// EI such that the joint as configured, without payload, bends `rad_per_pa`
    /// per pascal of ΔP near straight. The response is linear in 1/EI plus a
    /// gravity term, so a few secant steps converge.
    fn solve_stiffness(&mut self) -> Result<f64> {
        // a_p is the slope of large moves, which the memory does not change
        // (the plays follow at their radius, the creep arrives): solve without it.
        let saved_memory = std::mem::replace(&mut self.memory, Memory::new(MemoryParams::NONE, self.kappa.len(), self.params.length_m)?);
        let saved_payload = self.params.payload_kg;
        let saved_force = self.params.tip_force_n;
        self.params.payload_kg = 0.0;
        self.params.tip_force_n = [0.0; 3];
        let dp = 2000.0; // small ΔP₃: 2 kPa, about 1.4° of bend
        let target = self.params.rad_per_pa * dp;
        let base = 0.2e6;
        let pressures = [base - dp, base, base + dp, base];
        let bend_for = |rod: &mut Rod, ei: f64| -> Result<f64> {
            rod.stiffness = ei;
            rod.kappa.iter_mut().for_each(|k| *k = [0.0, 0.0]);
            rod.settle(pressures)?;
            let (_, v) = rod.kappa.iter().fold((0.0, 0.0), |(a, b), k| (a + k[0], b + k[1]));
            Ok(v * rod.ds())
        };
        // Without gravity θ = 2ΔP·A·b·h/EI: the starting guess.
        let p = &self.params;
        let mut ei = 2.0 * dp * p.bellows_area_m2 * p.bellows_offset_m * p.length_m / target;
        for _ in 0..30 {
            let theta = bend_for(self, ei)?;
            // θ ∝ 1/(EI/h + G): scale EI so that the elastic part absorbs the miss.
            let g_part = 2.0 * dp * self.params.bellows_area_m2 * self.params.bellows_offset_m / theta - ei / self.params.length_m;
            let next = (2.0 * dp * self.params.bellows_area_m2 * self.params.bellows_offset_m / target - g_part) * self.params.length_m;
            if next <= 0.0 {
                return Err(ModelError::Geometry("the hanging loads alone are stiffer than the target a_p allows".into()));
            }
            if ((next - ei) / ei).abs() < 1e-10 {
                ei = next;
                break;
            }
            ei = next;
        }
        self.params.payload_kg = saved_payload;
        self.params.tip_force_n = saved_force;
        self.memory = saved_memory;
        self.kappa.iter_mut().for_each(|k| *k = [0.0, 0.0]);
        Ok(ei)
    }

    /// The bend of the proximal (0 … h/2) and distal (h/2 … h) halves read as
    /// constant-curvature sections: each half's end frame relative to its start,
    /// through the one-section inverse. Ground truth for the halves.
    pub fn half_bends(&self) -> Result<(Bend, Bend)> {
        let nodes = self.node_frames();
        let mid = self.frame_at(&nodes, 0.5 * self.params.length_m);
        let tip = *nodes.last().unwrap_or(&Frame::identity());
        let (b, _) = crate::kinematics::bend_from_rotation(&mid.rotation)?;
        let (a, _) = crate::kinematics::bend_from_rotation(&(mid.inverse() * tip).rotation)?;
        Ok((b, a))
    }

    /// Curvature (κx, κy) of each segment, rad/m.
    pub fn curvature(&self) -> &[[f64; 2]] {
        &self.kappa
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn whole_bend(rod: &Rod) -> f64 {
        let (_, v) = rod.curvature().iter().fold((0.0, 0.0), |(a, b), k| (a + k[0], b + k[1]));
        v * rod.ds()
    }

    #[test]
    fn unloaded_joint_bends_one_radian_per_a_p() {
        // The slope of a large move: both points approached from below, so
        // the hysteresis offsets them alike.
        let mut rod = Rod::new(RodParams::default()).expect("defaults");
        let dp = 0.02e6;
        rod.settle([0.2e6 - dp, 0.2e6, 0.2e6 + dp, 0.2e6]).expect("settles");
        let first = whole_bend(&rod);
        rod.settle([0.2e6 - 2.0 * dp, 0.2e6, 0.2e6 + 2.0 * dp, 0.2e6]).expect("settles");
        let per_a_p = (whole_bend(&rod) - first) / dp * 0.084e6;
        assert!((per_a_p - 1.0).abs() < 0.02, "{per_a_p} rad per 0.084 MPa");
        assert!(rod.stiffness_n_m2() > 1.0 && rod.stiffness_n_m2() < 20.0, "{}", rod.stiffness_n_m2());
    }

    #[test]
    fn payload_bends_the_two_halves_differently() {
        let p = RodParams { payload_kg: 9.0, ..Default::default() };
        let mut rod = Rod::new(p).expect("valid");
        let dp = 0.12e6;
        rod.settle([0.2e6 - dp, 0.2e6, 0.2e6 + dp, 0.2e6]).expect("settles");
        let (prox, dist) = rod.half_bends().expect("bent less than pi");
        // The hanging payload's lever arm grows towards the base, so the proximal
        // half, which carries the larger restoring moment, bends less.
        assert!(prox.v_rad > 0.0 && dist.v_rad > 0.0);
        let ratio = dist.v_rad / prox.v_rad;
        assert!(ratio > 1.05, "distal {} vs proximal {} (ratio {ratio})", dist.v_rad, prox.v_rad);
        // And the payload costs bend against the unloaded joint.
        let mut light = Rod::new(RodParams::default()).expect("valid");
        light.settle([0.2e6 - dp, 0.2e6, 0.2e6 + dp, 0.2e6]).expect("settles");
        assert!(whole_bend(&light) > whole_bend(&rod) * 1.5);
    }

    #[test]
    fn lateral_tip_force_makes_an_s_shape_when_levelled() {
        // A force towards +x at the tip with the bellows holding the tip level.
        let p = RodParams { tip_force_n: [30.0, 0.0, 0.0], gravity_m_s2: 0.0, ..Default::default() };
        let mut rod = Rod::new(p).expect("valid");
        rod.settle([0.2e6; 4]).expect("settles");
        let (prox, dist) = rod.half_bends().expect("valid");
        // The force's moment reverses along the joint: the base half bends towards +x more.
        assert!(prox.v_rad > dist.v_rad, "{prox:?} {dist:?}");
    }

    #[test]
    fn step_response_settles_to_the_static_shape() {
        let mut rod = Rod::new(RodParams::default().elastic()).expect("defaults");
        let pressures = [0.15e6, 0.2e6, 0.25e6, 0.2e6];
        let mut stat = rod.clone();
        stat.settle(pressures).expect("settles");
        let mut peak: f64 = 0.0;
        for _ in 0..5000 {
            rod.step(1e-3, pressures);
            peak = peak.max(whole_bend(&rod));
        }
        assert!((whole_bend(&rod) - whole_bend(&stat)).abs() < 1e-6);
        // Underdamped (ζ = 0.35): it overshoots.
        assert!(peak > whole_bend(&stat) * 1.05);
    }

    #[test]
    fn the_joint_lands_apart_from_above_and_below_by_the_hysteresis_width() {
        let settle_via = |gravity: f64, via_pa: f64| {
            let mut rod = Rod::new(RodParams { gravity_m_s2: gravity, ..Default::default() }).expect("valid");
            rod.settle([0.2e6 - via_pa, 0.2e6, 0.2e6 + via_pa, 0.2e6]).expect("settles");
            rod.settle([0.2e6 - 0.03e6, 0.2e6, 0.2e6 + 0.03e6, 0.2e6]).expect("settles");
            whole_bend(&rod)
        };
        let width = MemoryParams::default().hysteresis_width_rad;
        // Without gravity the gap is exactly the width (the plays saturate both ways).
        let gap = settle_via(0.0, 0.08e6) - settle_via(0.0, -0.02e6);
        assert!((gap - width).abs() < 1e-3 * width, "gap {}° against {}°", gap.to_degrees(), width.to_degrees());
        // Hanging loads add a stiffness the memory does not act on: narrower.
        let hanging = settle_via(9.81, 0.08e6) - settle_via(9.81, -0.02e6);
        assert!(hanging > 0.5 * width && hanging < width, "{}°", hanging.to_degrees());
        // Creep (alone: an overshoot would drag the plays past the target):
        // after a step the joint is short of its static bend by up to the
        // creep share, and arrives.
        let creep_only = MemoryParams { hysteresis_width_rad: 0.0, hysteresis_share: 0.0, ..Default::default() };
        let mut rod = Rod::new(RodParams { memory: creep_only, ..Default::default() }).expect("valid");
        let p = [0.17e6, 0.2e6, 0.23e6, 0.2e6];
        let mut stat = rod.clone();
        stat.settle(p).expect("settles");
        for _ in 0..2000 {
            rod.step(1e-3, p);
        }
        let short = 1.0 - whole_bend(&rod) / whole_bend(&stat);
        let c = MemoryParams::default().creep_share;
        assert!(short > 0.5 * c && short < c, "2 s after the step: {short} short against a creep share of {c}");
        for _ in 0..60_000 {
            rod.step(1e-3, p);
        }
        assert!((whole_bend(&rod) / whole_bend(&stat) - 1.0).abs() < 1e-4);
    }

    #[test]
    fn range_is_enforced() {
        let mut rod = Rod::new(RodParams::default()).expect("defaults");
        for _ in 0..3000 {
            rod.step(1e-3, [0.0, 0.2e6, 0.41e6, 0.2e6]);
        }
        assert!(whole_bend(&rod) <= std::f64::consts::FRAC_PI_2 + 1e-12);
        assert!(Rod::new(RodParams { segments: 1, ..Default::default() }).is_err());
        assert!(Rod::new(RodParams { payload_kg: -1.0, ..Default::default() }).is_err());
    }
}
