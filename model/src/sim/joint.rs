//! The whole simulated joint: regulators → bellows pressures → rod shape →
//! as-built coil inductances → tank frequencies, plus the IMU's view.

use std::collections::VecDeque;
use std::sync::{Arc, Mutex};

use nalgebra::{Rotation3, UnitQuaternion};
use serde::{Deserialize, Serialize};

use super::coupling::{CouplingTables, reflected};
use super::imu::{ImuParams, SimImu};
use super::regulator::{PneumaticParams, Regulator};
use super::rng::SimRng;
use super::rod::{Rod, RodParams};
use super::sensor::{AsBuilt, BuildTolerances, OPPOSITE_CHANNELS, SensorParams};
use super::thermal::{PartCoefficients, REFERENCE_C, ThermalParams, copper_resistance_scale};
use crate::error::{ModelError, Result, finite};
use crate::geometry::JointGeometry;
use crate::kinematics::{Bend, Frame};

/// The default seed of the build errors, the IMU bias and all noise.
pub const DEFAULT_SEED: u64 = 0xB311_0005;

/// Everything that defines a simulated joint (defaults: docs/simulator.md).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SimConfig {
    /// The joint as drawn; the build errs from it by `tolerances`.
    pub geometry: JointGeometry,
    /// Mechanics.
    pub rod: RodParams,
    /// Build errors the host does not know.
    pub tolerances: BuildTolerances,
    /// IMU error model.
    pub imu: ImuParams,
    /// Regulators, tubes and bellows volumes.
    #[serde(default)]
    pub pneumatics: PneumaticParams,
    /// How the sensor changes in use: coils growing with pressure, coupling between circuits.
    #[serde(default)]
    pub sensor: SensorParams,
    /// Ambient temperature and the parts that follow it.
    #[serde(default)]
    pub thermal: ThermalParams,
    /// Seed of the build errors, the IMU bias and all noise.
    pub seed: u64,
}

impl Default for SimConfig {
    fn default() -> Self {
        SimConfig {
            geometry: JointGeometry::default(),
            rod: RodParams::default(),
            tolerances: BuildTolerances::default(),
            imu: ImuParams::default(),
            pneumatics: PneumaticParams::default(),
            sensor: SensorParams::default(),
            thermal: ThermalParams::default(),
            seed: DEFAULT_SEED,
        }
    }
}

impl SimConfig {
    /// A joint built exactly to drawing with a perfect IMU: for tests that
    /// compare against the model to the last digit.
    pub fn exact() -> Self {
        SimConfig { tolerances: BuildTolerances::EXACT, imu: ImuParams::PERFECT, ..Default::default() }
    }

    /// The joint without the error sources of the estimate: no material
    /// memory, rigid and uncoupled coils, no regulator dead band, a prompt
    /// IMU whose tare holds, 25 °C. The orifice and the flow limit stay:
    /// they are the plant's dynamics, not an error of what the sensor reads.
    /// The robustness experiment's base, which then adds one effect at a time.
    pub fn without_effects(self) -> Self {
        SimConfig {
            rod: self.rod.elastic(),
            sensor: SensorParams::RIGID,
            pneumatics: PneumaticParams { dead_band_pa: 0.0, ..self.pneumatics },
            imu: ImuParams { latency_s: 0.0, heading_drift_rad_per_s: 0.0, ..self.imu },
            thermal: ThermalParams { ramp_k_per_s: 0.0, start_c: REFERENCE_C, ..self.thermal },
            ..self
        }
    }

    /// Checks the parts a [`SimJoint`] does not check as it builds them.
    pub fn validate(&self) -> Result<()> {
        self.sensor.validate()?;
        self.thermal.validate()?;
        self.imu.validate()?;
        self.pneumatics.validate()
    }
}

/// The simulated joint.
#[derive(Debug, Clone)]
pub struct SimJoint {
    rod: Rod,
    regulators: [Regulator; 4],
    commands_pa: [f64; 4],
    /// The four circuits the host reads.
    sensor: Circuits,
    imu: SimImu,
    rng: SimRng,
    /// Relative inductance drop per channel from nearby metal (eddy currents), 0 = none.
    metal_bias: [f64; 4],
    time_s: f64,
    memo: InductanceMemo,
    sensor_params: SensorParams,
    /// The mutual inductances between circuits, when they couple.
    coupling: Option<Arc<CouplingTables>>,
    thermal: ThermalParams,
    /// When the present thermal profile started, seconds of joint time.
    thermal_origin_s: f64,
    /// The plate's true rotation at past steps, for the IMU's latency.
    history: VecDeque<(f64, Rotation3<f64>)>,
    /// The coils on the opposite bellows (a second LDC1614's), for the
    /// antagonist-difference comparison; its own build errors and parts.
    opposite: Circuits,
}

/// One set of four circuits: the coils and tanks as built, and what moves
/// them in use (their capacitors' temperature coefficients, their wire).
#[derive(Debug, Clone)]
struct Circuits {
    built: AsBuilt,
    parts: PartCoefficients,
    /// Each circuit's wire resistance at 25 °C, ohms.
    wire_ohm: [f64; 4],
}

impl Circuits {
    fn new(built: AsBuilt, parts: PartCoefficients, geometry: &JointGeometry) -> Self {
        let wire_ohm = built.wire_resistance_ohm(geometry.wire_resistance_ohm_per_m);
        Circuits { built, parts, wire_ohm }
    }

    /// The tank capacitances at `temperature_c`, farads.
    fn capacitance_f(&self, temperature_c: f64) -> [f64; 4] {
        self.parts.capacitance_f(self.built.tank_capacitance_f, temperature_c)
    }

    /// The inductances `l_h` as each driven channel sees them with the other
    /// three circuits of the set shorted through `ground_ohm` per pin and
    /// coupled by `mutuals_h` ([`reflected`]), at `temperature_c`.
    fn coupled(&self, l_h: [f64; 4], temperature_c: f64, ground_ohm: f64, mutuals_h: &[[f64; 4]; 4]) -> Result<[f64; 4]> {
        let f = self.built.frequencies(l_h, self.capacitance_f(temperature_c))?;
        let copper = copper_resistance_scale(temperature_c);
        let r_loop = self.wire_ohm.map(|r| r * copper + 2.0 * ground_ohm);
        Ok(reflected(l_h, f, mutuals_h, r_loop))
    }
}

/// The last circuit inductances computed, with the rod shape they are for.
///
/// Why: the coils' inductances (a mutual-inductance integral for every pair
/// of loops) are what the simulator spends its time on, over half of the
/// mock's thread at 1 kHz, and at constant pressure the rod comes to rest
/// bit for bit (the regulators and the damped rod reach a fixed point of
/// their floating-point updates), so they are asked again for the same
/// shape. The shape is the whole of their input besides the as-built
/// sensor, which never changes, so a hit returns exactly what a fresh
/// computation would. A Mutex rather than a RefCell keeps the joint `Sync`.
#[derive(Debug, Default)]
struct InductanceMemo(Mutex<Option<Memoised>>);

/// A rod shape (each segment's curvature), the bellows' pressures (which
/// grow the coils), the circuits' inductances for them, and the halves'
/// bends on that shape once asked for (the coupling's tables need them at
/// every reading, and the mock reads many times per set).
type Memoised = (Vec<[f64; 2]>, [f64; 4], [f64; 4], Option<(Bend, Bend)>);

impl Clone for InductanceMemo {
    fn clone(&self) -> Self {
        InductanceMemo(Mutex::new(self.0.lock().ok().and_then(|m| m.clone())))
    }
}

impl SimJoint {
    /// Builds the joint (draws its as-built errors) and lets it hang at rest.
    pub fn new(config: &SimConfig) -> Result<Self> {
        config.validate()?;
        let mut rng = SimRng::new(config.seed);
        let mut rod_params = config.rod.clone();
        rod_params.length_m = config.geometry.cable_length_m;
        rod_params.bellows_offset_m = config.geometry.bellows_offset_m;
        let rod = Rod::new(rod_params)?;
        let sensor = AsBuilt::build(&config.geometry, &config.tolerances, &mut rng)?;
        let imu = SimImu::new(config.imu, &mut rng);
        let reg = Regulator::new(config.pneumatics)?;
        let coupling = if config.sensor.coupling.enabled { Some(CouplingTables::shared(&config.geometry)?) } else { None };
        let sensor = Circuits::new(sensor, PartCoefficients::draw(config.thermal.dielectric, config.seed), &config.geometry);
        // Drawn apart from the main build, so that it stays the same with or without these.
        let opposite = Circuits::new(
            AsBuilt::build_on(&config.geometry, &config.tolerances, &mut SimRng::new(config.seed ^ 0x0990_5173), OPPOSITE_CHANNELS)?,
            PartCoefficients::draw(config.thermal.dielectric, config.seed ^ 0x0990_5174),
            &config.geometry,
        );
        Ok(SimJoint {
            rod,
            regulators: [reg; 4],
            commands_pa: [0.0; 4],
            sensor,
            imu,
            rng,
            metal_bias: [0.0; 4],
            time_s: 0.0,
            memo: InductanceMemo::default(),
            sensor_params: config.sensor,
            coupling,
            thermal: config.thermal,
            thermal_origin_s: 0.0,
            history: VecDeque::new(),
            opposite,
        })
    }

    /// Simulated time since start, seconds.
    pub fn time_s(&self) -> f64 {
        self.time_s
    }

    /// Sets the four regulator commands (gauge, Pa). Non-finite values are refused.
    pub fn set_commands_pa(&mut self, commands: [f64; 4]) -> Result<()> {
        for c in commands {
            finite("regulator command", c)?;
        }
        self.commands_pa = commands;
        Ok(())
    }

    /// The present commands.
    pub fn commands_pa(&self) -> [f64; 4] {
        self.commands_pa
    }

    /// Bellows pressures now, Pa.
    pub fn pressures_pa(&self) -> [f64; 4] {
        self.regulators.map(|r| r.bellows_pa())
    }

    /// Advances the joint by `dt_s` seconds.
    pub fn step(&mut self, dt_s: f64) {
        for (r, &c) in self.regulators.iter_mut().zip(&self.commands_pa) {
            r.step(dt_s, c);
        }
        self.rod.step(dt_s, self.pressures_pa());
        self.remember_rotation(dt_s);
        self.time_s += dt_s;
    }

    /// Keeps the plate's rotation, as it was when the step began, for as
    /// long as the IMU's latency needs it (so the latency counts in whole
    /// physics steps, and is at least one).
    fn remember_rotation(&mut self, dt_s: f64) {
        let latency = self.imu.params().latency_s;
        if latency <= 0.0 {
            return;
        }
        let now = self.time_s;
        self.history.push_back((now, self.rod.start_tip_frame().rotation));
        // Keep the newest entry at least `latency` older than the step's end, drop the older ones.
        let cutoff = now + dt_s - latency + 1e-9;
        while self.history.len() > 1 && self.history.get(1).is_some_and(|(t, _)| *t <= cutoff) {
            self.history.pop_front();
        }
    }

    /// Sets the regulators to their commands at once and lets the rod settle
    /// (a joint left long enough at constant pressure).
    pub fn settle(&mut self) -> Result<()> {
        for (r, &c) in self.regulators.iter_mut().zip(&self.commands_pa) {
            r.settle(c);
        }
        self.rod.settle(self.pressures_pa())?;
        self.history.clear();
        Ok(())
    }

    /// The ambient temperature now, °C.
    pub fn temperature_c(&self) -> f64 {
        self.thermal.temperature_c(self.time_s - self.thermal_origin_s)
    }

    /// Starts a new thermal profile now (its ramp counts from this moment).
    /// The parts keep the coefficients they were built with.
    pub fn set_thermal(&mut self, thermal: ThermalParams) -> Result<()> {
        thermal.validate()?;
        self.thermal = ThermalParams { dielectric: self.thermal.dielectric, ..thermal };
        self.thermal_origin_s = self.time_s;
        Ok(())
    }

    /// The tank capacitances at the present temperature, farads.
    pub fn tank_capacitance_f(&self) -> [f64; 4] {
        self.sensor.capacitance_f(self.temperature_c())
    }

    /// The reference clock's frequency relative to its nominal one at the
    /// present temperature: the chip's internal oscillator or an external one.
    pub fn reference_clock_scale(&self, internal: bool) -> f64 {
        let per_k = if internal { self.thermal.internal_clock_per_k } else { self.thermal.external_clock_per_k };
        1.0 + per_k * (self.temperature_c() - REFERENCE_C)
    }

    /// Each tank's R_P relative to its value at 25 °C: R_P = L/(R·C) falls as the copper warms.
    pub fn coil_rp_scale(&self) -> f64 {
        1.0 / copper_resistance_scale(self.temperature_c())
    }

    /// Changes the payload.
    pub fn set_payload_kg(&mut self, kg: f64) -> Result<()> {
        self.rod.set_payload_kg(kg)
    }

    /// Changes the lateral force at the distal plate (base coordinates, N).
    pub fn set_tip_force_n(&mut self, force: [f64; 3]) -> Result<()> {
        self.rod.set_tip_force_n(force)
    }

    /// Puts metal near a channel's bellows: its inductance drops by `fraction`.
    pub fn set_metal_bias(&mut self, channel: usize, fraction: f64) -> Result<()> {
        finite("metal bias", fraction)?;
        if !(0.0..0.5).contains(&fraction) {
            return Err(ModelError::OutOfRange { what: "metal bias", value: fraction, min: 0.0, max: 0.5 });
        }
        let slot = self.metal_bias.get_mut(channel).ok_or_else(|| ModelError::Geometry(format!("no channel {channel}")))?;
        *slot = fraction;
        Ok(())
    }

    /// Changes how the sensor behaves in use (the coupling's tables are
    /// integrated on first use).
    pub fn set_sensor_params(&mut self, params: SensorParams, geometry: &JointGeometry) -> Result<()> {
        params.validate()?;
        self.coupling = if params.coupling.enabled { Some(CouplingTables::shared(geometry)?) } else { None };
        self.sensor_params = params;
        Ok(())
    }

    /// True circuit inductances now, as the driven channel sees them: its
    /// coils on the rod's shape, any metal bias, and the other circuits
    /// reflected into it when they couple, henries.
    pub fn inductances_h(&self) -> Result<[f64; 4]> {
        let l = self.biased_inductances_h()?;
        match &self.coupling {
            None => Ok(l),
            Some(tables) => {
                let (proximal, distal) = self.memo_half_bends()?;
                let ground = self.sensor_params.coupling.ground_resistance_ohm;
                self.sensor.coupled(l, self.temperature_c(), ground, &tables.mutuals(proximal, distal))
            }
        }
    }

    /// The circuits' own inductances on the present shape with any metal's bias, uncoupled.
    fn biased_inductances_h(&self) -> Result<[f64; 4]> {
        let mut l = self.sensor_inductances_h()?;
        for (x, b) in l.iter_mut().zip(&self.metal_bias) {
            *x *= 1.0 - b;
        }
        Ok(l)
    }

    /// The opposite coils' circuits ([`OPPOSITE_CHANNELS`]: L3a, L4a, L1b,
    /// L2b) as their own driven channels see them, henries. Metal near a
    /// channel's bellows is near its coil only. When the circuits couple,
    /// each set of four couples within itself (the opposite set is the main
    /// one turned by 180°, so the same tables serve with the bends negated);
    /// the couplings between the two sets are not modelled.
    pub fn opposite_inductances_h(&self) -> Result<[f64; 4]> {
        let l = self.opposite.built.inductances(&self.rod, self.pressures_pa(), self.sensor_params.radius_growth_per_pa)?;
        match &self.coupling {
            None => Ok(l),
            Some(tables) => {
                let (proximal, distal) = self.memo_half_bends()?;
                let ground = self.sensor_params.coupling.ground_resistance_ohm;
                self.opposite.coupled(l, self.temperature_c(), ground, &tables.mutuals(proximal.scaled(-1.0), distal.scaled(-1.0)))
            }
        }
    }

    /// The opposite set's tank frequencies now, hertz.
    pub fn opposite_frequencies_hz(&self) -> Result<[f64; 4]> {
        self.opposite.built.frequencies(self.opposite_inductances_h()?, self.opposite.capacitance_f(self.temperature_c()))
    }

    /// The drop of each channel's inductance from the coupling alone, relative (0 when off).
    pub fn coupling_drop(&self) -> Result<[f64; 4]> {
        let coupled = self.inductances_h()?;
        let l = self.biased_inductances_h()?;
        Ok([0, 1, 2, 3].map(|c| 1.0 - coupled[c] / l[c]))
    }

    /// The as-built circuits' inductances on the rod's present shape, from
    /// the memo when the shape is the one it holds.
    fn sensor_inductances_h(&self) -> Result<[f64; 4]> {
        let shape = self.rod.curvature();
        let pressures = self.pressures_pa();
        // A poisoned memo (a panic elsewhere while it was held) is only a missed shortcut.
        if let Ok(memo) = self.memo.0.lock()
            && let Some((at, p, l, _)) = memo.as_ref()
            && at.as_slice() == shape
            && *p == pressures
        {
            return Ok(*l);
        }
        let l = self.sensor.built.inductances(&self.rod, pressures, self.sensor_params.radius_growth_per_pa)?;
        if let Ok(mut memo) = self.memo.0.lock() {
            *memo = Some((shape.to_vec(), pressures, l, None));
        }
        Ok(l)
    }

    /// The halves' bends on the present shape, from the memo when it holds them.
    fn memo_half_bends(&self) -> Result<(Bend, Bend)> {
        let shape = self.rod.curvature();
        if let Ok(memo) = self.memo.0.lock()
            && let Some((at, _, _, Some(b))) = memo.as_ref()
            && at.as_slice() == shape
        {
            return Ok(*b);
        }
        let b = self.rod.half_bends()?;
        if let Ok(mut memo) = self.memo.0.lock()
            && let Some((at, _, _, slot)) = memo.as_mut()
            && at.as_slice() == shape
        {
            *slot = Some(b);
        }
        Ok(b)
    }

    /// True tank frequencies now, hertz.
    pub fn frequencies_hz(&self) -> Result<[f64; 4]> {
        self.sensor.built.frequencies(self.inductances_h()?, self.tank_capacitance_f())
    }

    /// Mechanics.
    pub fn rod(&self) -> &Rod {
        &self.rod
    }

    /// Frame of the distal plate.
    pub fn tip_frame(&self) -> Frame {
        self.rod.tip_frame()
    }

    /// True rotation of the distal plate relative to the base.
    pub fn tip_rotation(&self) -> Rotation3<f64> {
        self.tip_frame().rotation
    }

    /// What the IMU reports now (draws noise): the plate as it was one
    /// latency ago, or as far back as the joint has moved since it settled.
    pub fn imu_reading(&mut self) -> UnitQuaternion<f64> {
        let truth = match self.history.front() {
            Some((_, r)) => *r,
            None => self.tip_rotation(),
        };
        self.imu.read(&truth, self.time_s, &mut self.rng)
    }

    /// True (proximal, distal) halves read as constant-curvature sections.
    pub fn half_bends(&self) -> Result<(Bend, Bend)> {
        self.rod.half_bends()
    }

    /// The simulator's random source (for readout noise drawn by the caller).
    pub fn rng(&mut self) -> &mut SimRng {
        &mut self.rng
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn at_rest_the_shape_repeats_bit_for_bit_and_the_memo_gives_what_a_fresh_computation_would() {
        let mut j = SimJoint::new(&SimConfig::default()).expect("defaults");
        j.set_commands_pa([0.18e6, 0.2e6, 0.23e6, 0.2e6]).expect("finite");
        let fresh = |j: &SimJoint| {
            let mut l = j.sensor.built.inductances(&j.rod, j.pressures_pa(), j.sensor_params.radius_growth_per_pa).expect("valid");
            if let Some(t) = &j.coupling {
                let (p, d) = j.rod.half_bends().expect("valid");
                let f = j.sensor.built.frequencies(l, j.tank_capacitance_f()).expect("valid");
                let r = j.sensor.wire_ohm.map(|r| r + 20.0);
                l = reflected(l, f, &t.mutuals(p, d), r);
            }
            l
        };
        // Moving: every answer is a fresh one.
        for _ in 0..50 {
            j.step(1e-3);
            assert_eq!(j.inductances_h().expect("valid"), fresh(&j));
        }
        // The mock's physics step, at constant pressure: the shape comes to rest.
        let mut still_from = None;
        for i in 0..180_000 {
            let before = j.rod.curvature().to_vec();
            j.step(1e-3);
            if j.rod.curvature() == before.as_slice() {
                still_from.get_or_insert(i);
            } else {
                still_from = None;
            }
        }
        // (Measured: still from step 5 048, about 5 s, before the bellows
        // crept; with the default creep (τ = 5 s), from step 73 457: the
        // creep's last 2e-7 rad takes about 11 τ.)
        assert!(still_from.is_some_and(|i| i < 90_000), "the rod comes to rest bit for bit: {still_from:?}");
        let l = j.inductances_h().expect("valid");
        assert_eq!(l, fresh(&j));
        j.step(1e-3);
        assert_eq!(j.inductances_h().expect("valid"), l, "the same shape, the same inductances");
        // A new pressure moves it, and the memo does not answer for the old shape.
        j.set_commands_pa([0.25e6, 0.2e6, 0.15e6, 0.2e6]).expect("finite");
        j.step(1e-3);
        let moved = j.inductances_h().expect("valid");
        assert_eq!(moved, fresh(&j));
        assert_ne!(moved, l);
        // Metal bias applies on top of a memoised answer too.
        j.set_metal_bias(0, 0.1).expect("valid");
        let mut no_metal = j.clone();
        no_metal.set_metal_bias(0, 0.0).expect("valid");
        let unbiased = no_metal.sensor_inductances_h().expect("valid")[0];
        assert_eq!(j.sensor_inductances_h().expect("valid")[0], unbiased, "the memo holds the coils, not the bias");
        assert!(j.inductances_h().expect("valid")[0] < moved[0] * 0.9001);
        // A clone carries the memo and answers the same.
        assert_eq!(j.clone().inductances_h().expect("valid"), j.inductances_h().expect("valid"));
    }

    #[test]
    fn pressure_step_moves_the_joint_and_the_inductances() {
        let mut j = SimJoint::new(&SimConfig::default()).expect("defaults");
        j.set_commands_pa([0.2e6; 4]).expect("finite");
        j.settle().expect("settles");
        let l0 = j.inductances_h().expect("valid");
        // ΔP₃ > 0 bends towards bellows 1: ch0 (bellows 1, distal) rises.
        j.set_commands_pa([0.15e6, 0.2e6, 0.25e6, 0.2e6]).expect("finite");
        for _ in 0..3000 {
            j.step(1e-3);
        }
        let l1 = j.inductances_h().expect("valid");
        assert!(l1[0] > l0[0] && l1[2] < l0[2], "{l0:?} → {l1:?}");
        let (prox, dist) = j.half_bends().expect("valid");
        assert!(prox.v_rad > 0.25 && dist.v_rad > 0.25, "{prox:?} {dist:?}");
        // Reached from below: short by the regulator's dead band.
        assert!((j.pressures_pa()[2] - (0.25e6 - PneumaticParams::default().dead_band_pa)).abs() < 1.0);
        assert!(j.set_commands_pa([f64::NAN, 0.0, 0.0, 0.0]).is_err());
    }

    #[test]
    fn metal_lowers_one_channel() {
        // Uncoupled, so that the other channels see nothing of it.
        let config = SimConfig { sensor: SensorParams::RIGID, ..Default::default() };
        let mut j = SimJoint::new(&config).expect("valid");
        let l0 = j.inductances_h().expect("valid");
        j.set_metal_bias(1, 0.01).expect("in range");
        let l1 = j.inductances_h().expect("valid");
        assert!((l1[1] / l0[1] - 0.99).abs() < 1e-12 && l1[0] == l0[0]);
        assert!(j.set_metal_bias(7, 0.01).is_err());
    }

    #[test]
    fn the_imu_reports_the_plate_as_it_was_one_latency_ago() {
        let imu = ImuParams { latency_s: 0.005, ..ImuParams::PERFECT };
        let mut j = SimJoint::new(&SimConfig { imu, ..Default::default() }).expect("valid");
        j.set_commands_pa([0.15e6, 0.2e6, 0.25e6, 0.2e6]).expect("finite");
        let mut past = Vec::new();
        // (All four bellows fill at the flow limit at first: the bend starts after about 0.25 s.)
        for _ in 0..400 {
            past.push(j.tip_rotation());
            j.step(1e-3);
        }
        past.push(j.tip_rotation());
        let reading = j.imu_reading().to_rotation_matrix();
        // Five steps of 1 ms back; the joint moves several degrees per 5 ms here.
        let apart = |r: &Rotation3<f64>| (reading.matrix() - r.matrix()).norm();
        assert!(apart(&past[past.len() - 6]) < 1e-9, "{}", apart(&past[past.len() - 6]));
        assert!(apart(&past[past.len() - 1]) > 1e-4, "{}", apart(&past[past.len() - 1]));
    }

    #[test]
    fn temperature_moves_the_tanks_by_their_coefficients_and_the_clock_by_its_own() {
        use crate::sim::thermal::Dielectric;
        for dielectric in [Dielectric::C0G, Dielectric::X7R] {
            // Uncoupled: the reflected term depends on ω through R a little (1e-8).
            let thermal = ThermalParams { dielectric, ..Default::default() };
            let config = SimConfig { thermal, sensor: SensorParams::RIGID, ..Default::default() };
            let mut j = SimJoint::new(&config).expect("valid");
            let f25 = j.frequencies_hz().expect("valid");
            let alpha = PartCoefficients::draw(dielectric, config.seed).capacitor_per_k;
            j.set_thermal(ThermalParams { start_c: 35.0, ..Default::default() }).expect("valid");
            let f35 = j.frequencies_hz().expect("valid");
            for c in 0..4 {
                // f ∝ C^−½: the frequency moves by (1 + α·ΔT)^−½.
                let expect = (1.0 + alpha[c] * 10.0).powf(-0.5);
                assert!((f35[c] / f25[c] - expect).abs() < 1e-12, "{dielectric:?} ch{c}: {} against {expect}", f35[c] / f25[c]);
            }
            assert!((j.reference_clock_scale(true) - (1.0 - 130e-6)).abs() < 1e-15, "the internal oscillator's −13 ppm/K");
            assert!((j.reference_clock_scale(false) - (1.0 + 4e-6)).abs() < 1e-15);
            assert!((j.coil_rp_scale() - 1.0 / 1.039).abs() < 1e-12, "R_P falls as the copper's resistance rises 3.9 %");
        }
    }

    #[test]
    fn coupling_lowers_each_channel_by_the_reflected_amount() {
        let mut j = SimJoint::new(&SimConfig::default()).expect("defaults");
        j.set_commands_pa([0.17e6, 0.22e6, 0.23e6, 0.18e6]).expect("finite");
        j.settle().expect("settles");
        let drop = j.coupling_drop().expect("valid");
        let l = j.sensor_inductances_h().expect("valid");
        let (p, d) = j.half_bends().expect("valid");
        let m = CouplingTables::shared(&SimConfig::default().geometry).expect("valid").mutuals(p, d);
        for c in 0..4 {
            // ≈ Σ k² (ωL ≫ R): 6e-4 from the neighbour on its half, a little from the others.
            let k2: f64 = (0..4).filter(|&o| o != c).map(|o| m[c][o].powi(2) / (l[c] * l[o])).sum();
            assert!((drop[c] - k2).abs() < 0.01 * k2, "ch{c}: drop {} against Σk² {k2}", drop[c]);
            assert!((4e-4..9e-4).contains(&drop[c]), "ch{c}: {}", drop[c]);
        }
        let rigid =
            SensorParams { coupling: crate::sim::coupling::CouplingParams { enabled: false, ..Default::default() }, ..SensorParams::RIGID };
        j.set_sensor_params(rigid, &SimConfig::default().geometry).expect("valid");
        assert_eq!(j.coupling_drop().expect("valid"), [0.0; 4]);
    }

    #[test]
    fn same_seed_same_joint() {
        let a = SimJoint::new(&SimConfig::default()).expect("defaults");
        let b = SimJoint::new(&SimConfig::default()).expect("defaults");
        assert_eq!(a.inductances_h().expect("valid"), b.inductances_h().expect("valid"));
        let c = SimJoint::new(&SimConfig { seed: 1, ..Default::default() }).expect("valid");
        assert_ne!(a.inductances_h().expect("valid"), c.inductances_h().expect("valid"));
    }
}
