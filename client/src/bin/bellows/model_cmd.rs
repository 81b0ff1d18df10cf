//! `bellows model …`: the paper's model results and design figures, offline.

use anyhow::{Context, Result, bail};
use bellows_model::design::design;
use bellows_model::geometry::{CircuitLayout, JointGeometry};
use bellows_model::inductance::{self, Loop, mutual::NeumannOptions};
use bellows_model::kinematics::Bend;
use bellows_model::paper::{fig6_ratio, table1::table1, table2::table2};
use clap::{Args, Subcommand, ValueEnum};
use nalgebra::Vector3;
use serde_json::json;

#[derive(Debug, Subcommand)]
pub enum ModelCommand {
    /// Table I: v_a regressed on four sensor combinations over the model grid.
    Table1(TableArgs),
    /// Table II: a 2 cm lateral displacement estimated with 1, 2 and 3 circuits.
    Table2(TableArgs),
    /// Fig. 6: how fast dM/dh' falls with separation (ratio at 0.05 D vs 1 D).
    Fig6(JsonArg),
    /// Mutual inductance of two circular filaments.
    #[command(allow_negative_numbers = true)]
    Mutual(MutualArgs),
    /// The four circuits of one section at a bend (u, v).
    #[command(allow_negative_numbers = true)]
    Section(SectionArgs),
    /// Sensor-design figures (Section III-C) for a geometry.
    #[command(allow_negative_numbers = true)]
    Design(DesignArgs),
    /// Draw the joint of the model at a pose: cable, bellows, coils, plates, arm and frames (PNG).
    Draw(DrawArgs),
}

#[derive(Debug, Args)]
pub struct DrawArgs {
    /// u of the proximal half, degrees.
    #[arg(long, default_value_t = 0.0)]
    u_deg_proximal: f64,
    /// v of the proximal half, degrees.
    #[arg(long, default_value_t = 0.0)]
    v_deg_proximal: f64,
    /// u of the distal half, degrees.
    #[arg(long, default_value_t = 0.0)]
    u_deg_distal: f64,
    /// v of the distal half, degrees.
    #[arg(long, default_value_t = 0.0)]
    v_deg_distal: f64,
    /// Arm on the top plate, metres (0: none; the paper's 0.38).
    #[arg(long, default_value_t = 0.38)]
    arm_m: f64,
    /// The PNG to write.
    #[arg(long)]
    out: std::path::PathBuf,
    #[command(flatten)]
    geometry: GeometryArgs,
}

#[derive(Debug, Args)]
pub struct JsonArg {
    /// Print one JSON object instead of a table.
    #[arg(long)]
    json: bool,
}

#[derive(Debug, Args)]
pub struct TableArgs {
    #[command(flatten)]
    geometry: GeometryArgs,
    /// Print one JSON object instead of a table.
    #[arg(long)]
    json: bool,
}

/// The joint geometry; every default is the paper's joint (Section II).
#[derive(Debug, Args, Clone)]
pub struct GeometryArgs {
    /// b: bellows centre to central cable, metres.
    #[arg(long, default_value_t = 0.049)]
    bellows_offset_m: f64,
    /// h: central cable length between the plates, metres.
    #[arg(long, default_value_t = 0.197)]
    cable_length_m: f64,
    /// Convolutions (major diameters) between the plates; pitch = h / convolutions.
    #[arg(long, default_value_t = 26)]
    convolutions: u32,
    /// Loop radius (bellows minor radius), metres.
    #[arg(long, default_value_t = 0.0245)]
    loop_radius_m: f64,
    /// Wire radius, metres.
    #[arg(long, default_value_t = 0.00057)]
    wire_radius_m: f64,
    /// Tank capacitance, farads.
    #[arg(long, default_value_t = 100e-12)]
    tank_capacitance_f: f64,
    /// Wire resistance, ohms per metre.
    #[arg(long, default_value_t = 0.538)]
    wire_ohm_per_m: f64,
    /// Coils per half-circuit when --s is not given (at k·pitch, k = 1…N).
    #[arg(long, default_value_t = 12)]
    coils: usize,
    /// Coil arc positions from the section base, metres (default k·pitch).
    #[arg(long = "s-m", alias = "s", value_delimiter = ',')]
    s: Option<Vec<f64>>,
    /// Turns of each coil (default 1, 2, …, 2, 1).
    #[arg(long, value_delimiter = ',')]
    turns: Option<Vec<u32>>,
}

impl GeometryArgs {
    fn to_geometry(&self) -> Result<JointGeometry> {
        self.to_geometry_for_section(None)
    }

    /// The geometry, its coils checked against a section of `hs_m` (half the cable if `None`).
    fn to_geometry_for_section(&self, hs_m: Option<f64>) -> Result<JointGeometry> {
        if self.convolutions == 0 {
            bail!("--convolutions must be at least 1");
        }
        let pitch = self.cable_length_m / f64::from(self.convolutions);
        let circuit = match (&self.s, &self.turns) {
            (None, None) => CircuitLayout::evenly_spaced(self.coils, pitch),
            (Some(s), None) => CircuitLayout { arc_positions_m: s.clone(), turns: CircuitLayout::evenly_spaced(s.len(), pitch).turns },
            (None, Some(t)) => {
                CircuitLayout { arc_positions_m: CircuitLayout::evenly_spaced(t.len(), pitch).arc_positions_m, turns: t.clone() }
            }
            (Some(s), Some(t)) => CircuitLayout { arc_positions_m: s.clone(), turns: t.clone() },
        };
        let g = JointGeometry {
            bellows_offset_m: self.bellows_offset_m,
            cable_length_m: self.cable_length_m,
            convolutions: self.convolutions,
            loop_radius_m: self.loop_radius_m,
            wire_radius_m: self.wire_radius_m,
            circuit,
            tank_capacitance_f: self.tank_capacitance_f,
            wire_resistance_ohm_per_m: self.wire_ohm_per_m,
        };
        g.validate_for_section(hs_m.unwrap_or_else(|| g.half_length_m()))?;
        Ok(g)
    }
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum Method {
    /// Single integral of the closed-form vector potential (production).
    Fast,
    /// The Neumann double integral of Eq. 7 (reference).
    Neumann,
}

#[derive(Debug, Args)]
pub struct MutualArgs {
    /// Centre of loop 1, metres: X,Y,Z.
    #[arg(long = "c1-m", alias = "c1", value_parser = parse_vec3, allow_hyphen_values = true)]
    c1: Vector3<f64>,
    /// Unit normal of loop 1: X,Y,Z.
    #[arg(long, value_parser = parse_vec3, allow_hyphen_values = true)]
    n1: Vector3<f64>,
    /// Radius of loop 1, metres.
    #[arg(long = "r1-m", alias = "r1")]
    r1: f64,
    /// Centre of loop 2, metres: X,Y,Z.
    #[arg(long = "c2-m", alias = "c2", value_parser = parse_vec3, allow_hyphen_values = true)]
    c2: Vector3<f64>,
    /// Unit normal of loop 2: X,Y,Z.
    #[arg(long, value_parser = parse_vec3, allow_hyphen_values = true)]
    n2: Vector3<f64>,
    /// Radius of loop 2, metres.
    #[arg(long = "r2-m", alias = "r2")]
    r2: f64,
    /// Integration method.
    #[arg(long, value_enum, default_value_t = Method::Fast)]
    method: Method,
    /// Print one JSON object.
    #[arg(long)]
    json: bool,
}

#[derive(Debug, Args)]
pub struct SectionArgs {
    /// u of the section, degrees.
    #[arg(long, required_unless_present = "u_rad", conflicts_with = "u_rad")]
    u_deg: Option<f64>,
    /// v of the section, degrees.
    #[arg(long, required_unless_present = "v_rad", conflicts_with = "v_rad")]
    v_deg: Option<f64>,
    /// u of the section, radians.
    #[arg(long)]
    u_rad: Option<f64>,
    /// v of the section, radians.
    #[arg(long)]
    v_rad: Option<f64>,
    /// Section length, metres (default h/2).
    #[arg(long = "hs-m", alias = "hs")]
    hs: Option<f64>,
    #[command(flatten)]
    geometry: GeometryArgs,
    /// Print one JSON object.
    #[arg(long)]
    json: bool,
}

#[derive(Debug, Args)]
pub struct DesignArgs {
    /// Bend of the half towards bellows 1 at which to evaluate, degrees.
    #[arg(long, default_value_t = 0.0, conflicts_with = "v_rad")]
    v_deg: f64,
    /// The same in radians.
    #[arg(long)]
    v_rad: Option<f64>,
    /// Excitation frequency for Q, hertz (default: the LC resonance).
    #[arg(long)]
    excitation_hz: Option<f64>,
    #[command(flatten)]
    geometry: GeometryArgs,
    /// Print one JSON object.
    #[arg(long)]
    json: bool,
}

fn parse_vec3(s: &str) -> std::result::Result<Vector3<f64>, String> {
    let parts: Vec<&str> = s.split(',').collect();
    if parts.len() != 3 {
        return Err(format!("expected X,Y,Z (three comma-separated numbers), got {s:?}"));
    }
    let mut v = [0.0; 3];
    for (slot, p) in v.iter_mut().zip(parts) {
        *slot = p.trim().parse().map_err(|e| format!("{p:?} is not a number: {e}"))?;
    }
    Ok(Vector3::from(v))
}

fn print_json(value: &impl serde::Serialize) -> Result<()> {
    println!("{}", serde_json::to_string(value)?);
    Ok(())
}

pub fn run(cmd: ModelCommand) -> Result<()> {
    match cmd {
        ModelCommand::Table1(a) => table_1(a),
        ModelCommand::Table2(a) => table_2(a),
        ModelCommand::Fig6(a) => {
            let ratio = fig6_ratio()?;
            if a.json {
                return print_json(&json!({ "ratio": ratio }));
            }
            println!("|dM/dh'| at h' = 0.05 D is {ratio:.1} times that at h' = 1 D (coaxial loops, D = 1 m)");
            Ok(())
        }
        ModelCommand::Mutual(a) => mutual(a),
        ModelCommand::Section(a) => section(a),
        ModelCommand::Draw(a) => draw(a),
        ModelCommand::Design(a) => design_cmd(a),
    }
}

/// `model table1`: the paper's Table I from the model.
fn table_1(a: TableArgs) -> Result<()> {
    let t = table1(&a.geometry.to_geometry()?)?;
    if a.json {
        return print_json(&t);
    }
    println!("Table I: model estimates of v_a (4th-order polynomials, 243 poses)");
    println!("{:<32} {:>10} {:>12} {:>12} {:>12} {:>6}", "regression", "RMSE (°)", "R²", "paper RMSE", "paper R²", "terms");
    for r in &t.rows {
        println!("{:<32} {:>10.4} {:>12.8} {:>12.3} {:>12.7} {:>6}", r.regression, r.rmse_deg, r.r2, r.paper_rmse_deg, r.paper_r2, r.terms);
    }
    println!("rows 3 and 4 with the tensor-product basis (every x^i y^j, i, j ≤ 4):");
    for r in &t.tensor_rows {
        println!("{:<32} {:>10.4} {:>12.8} {:>12.3} {:>12.7} {:>6}", r.regression, r.rmse_deg, r.r2, r.paper_rmse_deg, r.paper_r2, r.terms);
    }
    Ok(())
}

/// `model table2`: the paper's Table II from the model.
fn table_2(a: TableArgs) -> Result<()> {
    let t = table2(&a.geometry.to_geometry()?)?;
    if a.json {
        return print_json(&t);
    }
    println!("Table II: model error estimating a 2 cm lateral displacement (estimate − truth)");
    println!("{:>8} {:>10} {:>10} {:>10} {:>10} {:>10} {:>10}", "circuits", "d (mm)", "paper", "l (mm)", "paper", "θ (°)", "paper");
    for r in &t.rows {
        println!(
            "{:>8} {:>10.2} {:>10.2} {:>10.2} {:>10.2} {:>10.2} {:>10.2}",
            r.circuits, r.d_err_mm, r.paper_d_err_mm, r.l_err_mm, r.paper_l_err_mm, r.theta_err_deg, r.paper_theta_err_deg
        );
    }
    println!("(the paper's 1-circuit d error is −(20 + 1.01) where its own θ implies +1.01 − 20; compare magnitudes)");
    Ok(())
}

/// `model mutual`: the mutual inductance of two loops.
fn mutual(a: MutualArgs) -> Result<()> {
    let l1 = Loop::new(a.c1, a.n1, a.r1).context("loop 1")?;
    let l2 = Loop::new(a.c2, a.n2, a.r2).context("loop 2")?;
    let m = match a.method {
        Method::Fast => inductance::mutual_fast(&l1, &l2)?,
        Method::Neumann => inductance::mutual_neumann(&l1, &l2, NeumannOptions::default())?.0,
    };
    if a.json {
        return print_json(&json!({ "mutual_h": m }));
    }
    println!("M = {m:.12e} H");
    Ok(())
}

/// `model section`: one section's four inductances and frequencies.
fn section(a: SectionArgs) -> Result<()> {
    let g = a.geometry.to_geometry_for_section(a.hs)?;
    let hs = a.hs.unwrap_or_else(|| g.half_length_m());
    let rad = |deg: Option<f64>, rad: Option<f64>| rad.or(deg.map(f64::to_radians)).unwrap_or(0.0);
    let bend = Bend::new(rad(a.u_deg, a.u_rad), rad(a.v_deg, a.v_rad))?;
    // Past 180° the coils pass through each other and the integrals cannot converge: say
    // what is wrong rather than "did not converge".
    anyhow::ensure!(
        bend.theta_rad() <= std::f64::consts::PI,
        "the bend θ = {:.1}° is out of range: a section bends at most 180°",
        bend.theta_rad().to_degrees()
    );
    let l = inductance::section_inductances_with(&g, &g.circuit, bend, hs)?;
    let mut f = [0.0; 4];
    for (fi, li) in f.iter_mut().zip(l) {
        *fi = inductance::resonant_frequency(li, g.tank_capacitance_f)?;
    }
    if a.json {
        return print_json(&json!({ "inductance_h": l, "frequency_hz": f }));
    }
    println!("{:>8} {:>14} {:>14}", "bellows", "L (µH)", "f (MHz)");
    for k in 0..4 {
        println!("{:>8} {:>14.6} {:>14.6}", k + 1, l[k] * 1e6, f[k] * 1e-6);
    }
    Ok(())
}

/// `model draw`: the joint drawn to a file.
fn draw(a: DrawArgs) -> Result<()> {
    let g = a.geometry.to_geometry()?;
    anyhow::ensure!(a.arm_m.is_finite() && a.arm_m >= 0.0, "--arm-m {} must be 0 or more", a.arm_m);
    let bend = |u: f64, v: f64| Bend::new(u.to_radians(), v.to_radians());
    let (p, d) = (bend(a.u_deg_proximal, a.v_deg_proximal)?, bend(a.u_deg_distal, a.v_deg_distal)?);
    let drawing = bellows_model::drawing::draw(&g, p, d, a.arm_m)?;
    let title = format!(
        "proximal (u, v) = ({:.0}°, {:.0}°), distal ({:.0}°, {:.0}°); b = {:.1} cm, h = {:.1} cm",
        a.u_deg_proximal,
        a.v_deg_proximal,
        a.u_deg_distal,
        a.v_deg_distal,
        g.bellows_offset_m * 100.0,
        g.cable_length_m * 100.0
    );
    crate::plot::draw_joint(&a.out, &drawing, &title).map_err(|e| anyhow::anyhow!("{e}"))?;
    println!("drew the joint to {}", a.out.display());
    Ok(())
}

/// `model design`: a coil's figures of merit.
fn design_cmd(a: DesignArgs) -> Result<()> {
    let g = a.geometry.to_geometry()?;
    let d = design(&g, a.v_rad.unwrap_or(a.v_deg.to_radians()), a.excitation_hz)?;
    if a.json {
        return print_json(&d);
    }
    println!("inductance        {:>12.4} µH", d.inductance_h * 1e6);
    println!("frequency         {:>12.4} MHz", d.frequency_hz * 1e-6);
    println!("dL/dθ             {:>12.4} µH/rad", d.dl_dtheta_h_per_rad * 1e6);
    println!("df/dθ             {:>12.2} kHz/rad", d.df_dtheta_hz_per_rad * 1e-3);
    println!("wire length       {:>12.3} m", d.wire_length_m);
    println!("resistance        {:>12.3} Ω", d.resistance_ohm);
    println!("Q (Eq. 8)         {:>12.1}", d.q_factor);
    Ok(())
}
