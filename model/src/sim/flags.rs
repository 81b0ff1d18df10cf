//! The command-line flags that shape the simulated plant, one declaration
//! for `bellows-mock` and `bellows experiment` (feature `clap`: the model's
//! maths needs none of it, and only those two binaries enable it).

use super::SimConfig;
use super::thermal::{Dielectric, REFERENCE_C, ThermalParams};

/// How far a temperature ramp goes by default, kelvin.
pub const DEFAULT_SPAN_K: f64 = 10.0;

/// The plant's error sources and ambient profile (docs/simulator.md).
#[derive(Debug, Clone, clap::Args)]
pub struct PlantFlags {
    /// The plant without a real joint's error sources (no hysteresis or
    /// creep, no dead band, rigid and uncoupled coils, a prompt IMU whose
    /// tare holds, 25 °C), for comparison.
    #[arg(long)]
    pub no_effects: bool,
    /// Ambient temperature at start, °C.
    #[arg(long, default_value_t = REFERENCE_C)]
    pub temperature_c: f64,
    /// Ambient ramp from the start, kelvin per minute (stops after --temperature-span-k).
    #[arg(long, default_value_t = 0.0)]
    pub temperature_ramp_k_per_min: f64,
    /// How far the ramp goes, kelvin.
    #[arg(long, default_value_t = DEFAULT_SPAN_K)]
    pub temperature_span_k: f64,
    /// The tank capacitors' dielectric: c0g (the paper's NP0) or x7r.
    #[arg(long, value_enum, default_value_t = Capacitors::C0g)]
    pub capacitors: Capacitors,
}

/// The tank capacitors' dielectric, as the flag names it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Capacitors {
    /// C0G (NP0), the paper's: 0 ± 30 ppm/K.
    C0g,
    /// X7R: −500 ppm/K ± 30 % (docs/simulator.md).
    X7r,
}

impl PlantFlags {
    /// `sim` as these flags shape it: without its error sources if asked,
    /// then with their ambient profile and dielectric.
    pub fn apply(&self, sim: SimConfig) -> SimConfig {
        let mut sim = if self.no_effects { sim.without_effects() } else { sim };
        sim.thermal = ThermalParams {
            start_c: self.temperature_c,
            ramp_k_per_s: self.temperature_ramp_k_per_min / 60.0,
            ramp_span_k: self.temperature_span_k,
            dielectric: match self.capacitors {
                Capacitors::C0g => Dielectric::C0G,
                Capacitors::X7r => Dielectric::X7R,
            },
            ..sim.thermal
        };
        sim
    }

    /// The flags set to something other than their defaults, by name.
    pub fn changed(&self) -> Vec<&'static str> {
        [
            ("--no-effects", self.no_effects),
            ("--temperature-c", self.temperature_c != REFERENCE_C),
            ("--temperature-ramp-k-per-min", self.temperature_ramp_k_per_min != 0.0),
            ("--temperature-span-k", self.temperature_span_k != DEFAULT_SPAN_K),
            ("--capacitors", self.capacitors != Capacitors::C0g),
        ]
        .into_iter()
        .filter_map(|(flag, set)| set.then_some(flag))
        .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        plant: PlantFlags,
    }

    #[test]
    fn the_defaults_change_nothing_and_each_flag_is_named() {
        let plain = Cli::parse_from(["x"]).plant;
        assert!(plain.changed().is_empty());
        let sim = plain.apply(SimConfig::default());
        // The span only matters with a ramp, which is 0.
        assert_eq!(sim.thermal, ThermalParams { ramp_span_k: DEFAULT_SPAN_K, ..SimConfig::default().thermal });
        let all = Cli::parse_from([
            "x",
            "--no-effects",
            "--temperature-c",
            "30",
            "--temperature-ramp-k-per-min",
            "1",
            "--temperature-span-k",
            "5",
            "--capacitors",
            "x7r",
        ])
        .plant;
        assert_eq!(
            all.changed(),
            ["--no-effects", "--temperature-c", "--temperature-ramp-k-per-min", "--temperature-span-k", "--capacitors"]
        );
        let sim = all.apply(SimConfig::default());
        assert_eq!((sim.thermal.start_c, sim.thermal.ramp_k_per_s, sim.thermal.ramp_span_k), (30.0, 1.0 / 60.0, 5.0));
        assert_eq!(sim.thermal.dielectric, Dielectric::X7R);
        assert_eq!(sim.sensor, SimConfig::default().without_effects().sensor, "without the error sources");
    }
}
