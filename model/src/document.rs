//! The calibration document: a calibration as users store, upload, export
//! and import it (docs/calibration.md). JSON through serde; every field is
//! validated before a document becomes a [`JointCalibration`], and each
//! failure names the exact field.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::estimator::{HalfCalibration, JointCalibration};
use crate::experiment::calibrate::HalfStats;
use crate::fit::{InputRange, Polynomial, exponents};
use crate::geometry::JointGeometry;

/// The format tag of version 1 of the document.
pub const FORMAT: &str = "bellows.calibration/1";

/// The four circuits, in the estimator's order: distal half a on bellows 1
/// and 2, proximal half b on bellows 3 and 4 (Fig. 3).
pub const CIRCUITS: [&str; 4] = ["L1a", "L2a", "L3b", "L4b"];

/// A stored calibration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CalibrationDocument {
    /// Always [`FORMAT`].
    pub format: String,
    /// The joint it belongs to (set by the server).
    #[serde(default)]
    pub joint: String,
    /// Version number on that joint (set by the server; 0 before it is stored).
    #[serde(default)]
    pub version: u32,
    /// SHA-256 of the content (set by the server).
    #[serde(default)]
    pub content_hash: String,
    /// When it was stored, µs since the Unix epoch (set by the server).
    #[serde(default)]
    pub created_at_us: i64,
    /// Half a.
    pub distal: HalfDocument,
    /// Half b.
    pub proximal: HalfDocument,
    /// Circuit name → LDC1614 channel (0–3) it is wired to.
    pub channel_map: BTreeMap<String, usize>,
    /// Total tank capacitance per channel it was fitted with, farads.
    pub tank_capacitance_f: [f64; 4],
    /// Joint geometry it was fitted with.
    pub geometry: JointGeometry,
    /// Where it came from.
    pub provenance: Provenance,
    /// How good it is.
    #[serde(default)]
    pub statistics: Statistics,
}

/// One half's polynomials.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HalfDocument {
    /// The two circuits it reads, by name.
    pub inputs: [String; 2],
    /// u of the half, radians.
    pub u: PolynomialDocument,
    /// v of the half, radians.
    pub v: PolynomialDocument,
}

/// A two-input polynomial in scaled inductances.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolynomialDocument {
    /// Total degree.
    pub degree: u32,
    /// Exponents of each term on the two scaled inputs, in order.
    pub terms: Vec<[u32; 2]>,
    /// One coefficient per term.
    pub coefficients: Vec<f64>,
    /// The fitted range of each input, henries: also its scaling,
    /// x' = (x − (min + max)/2) / ((max − min)/2).
    pub input_ranges_h: [RangeDocument; 2],
}

/// An inductance range.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RangeDocument {
    /// Lower end, henries.
    pub min: f64,
    /// Upper end, henries.
    pub max: f64,
}

/// Where a calibration came from.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Provenance {
    /// How it was made, e.g. "capture: two-variable degree-4 least squares".
    pub method: String,
    /// Who made it (the token's name).
    #[serde(default)]
    pub author: String,
    /// Runs whose samples it was fitted on.
    #[serde(default)]
    pub source_runs: Vec<i64>,
    /// Runs it was verified on.
    #[serde(default)]
    pub holdout_runs: Vec<i64>,
    /// The verification data's time ranges within those runs, µs since 1970 (empty: the whole runs).
    #[serde(default)]
    pub holdout_time_ranges_us: Vec<[i64; 2]>,
    /// Free text (an import notes the document it came from).
    #[serde(default)]
    pub notes: String,
}

/// Fit statistics (radians) and the orientation error (degrees).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Statistics {
    /// On the fitted samples.
    #[serde(default)]
    pub fit: Option<HalfStats>,
    /// On held-out samples.
    #[serde(default)]
    pub holdout: Option<HalfStats>,
    /// RMS orientation error on the held-out samples (Table III's measure), degrees.
    #[serde(default)]
    pub holdout_orientation_rmse_deg: Option<f64>,
    /// The same for the alternatives the report compares against, degrees.
    #[serde(default)]
    pub comparison: Option<Comparison>,
}

/// Table III's comparison on the same data, degrees.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Comparison {
    /// Two-variable, degree 4 (this calibration).
    pub two_variable: f64,
    /// Two-variable, degree 3.
    pub two_variable_degree3: f64,
    /// One-variable, degree 4.
    pub one_variable: f64,
}

/// A document that is not a valid calibration; the message names the field.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{0}")]
pub struct DocumentError(pub String);

fn err<T>(msg: impl Into<String>) -> Result<T, DocumentError> {
    Err(DocumentError(msg.into()))
}

/// Highest polynomial degree a document may carry.
pub const MAX_DEGREE: u32 = 8;

fn check_poly(path: &str, p: &PolynomialDocument) -> Result<Polynomial, DocumentError> {
    if !(1..=MAX_DEGREE).contains(&p.degree) {
        return err(format!("{path}.degree is {}; it must be 1 to {MAX_DEGREE}", p.degree));
    }
    let canonical = exponents(2, p.degree);
    if p.terms.len() != canonical.len() {
        return err(format!(
            "{path}.terms has {} terms; a degree-{} polynomial in 2 inputs has {}",
            p.terms.len(),
            p.degree,
            canonical.len()
        ));
    }
    for (i, (t, c)) in p.terms.iter().zip(&canonical).enumerate() {
        if t[..] != c[..] {
            return err(format!("{path}.terms[{i}] is {t:?}; term {i} of the canonical order is {c:?}"));
        }
    }
    if p.coefficients.len() != p.terms.len() {
        return err(format!("{path}.coefficients has {} values for {} terms", p.coefficients.len(), p.terms.len()));
    }
    if let Some(i) = p.coefficients.iter().position(|c| !c.is_finite()) {
        return err(format!("{path}.coefficients[{i}] is not finite"));
    }
    let mut ranges = Vec::with_capacity(2);
    for (i, r) in p.input_ranges_h.iter().enumerate() {
        let ok = r.min.is_finite() && r.max.is_finite() && r.min > 0.0 && r.max > r.min && r.max < 1e-2;
        if !ok {
            return err(format!("{path}.input_ranges_h[{i}] is {} to {} H; it must satisfy 0 < min < max < 10 mH", r.min, r.max));
        }
        ranges.push(InputRange { min: r.min, max: r.max });
    }
    Polynomial::new(p.degree, ranges, p.coefficients.clone()).map_err(|e| DocumentError(format!("{path}: {e}")))
}

fn poly_doc(p: &Polynomial) -> PolynomialDocument {
    let r = |i: usize| p.ranges.get(i).map_or(RangeDocument { min: 0.0, max: 0.0 }, |r| RangeDocument { min: r.min, max: r.max });
    PolynomialDocument {
        degree: p.degree,
        terms: exponents(2, p.degree).into_iter().map(|e| [e.first().copied().unwrap_or(0), e.get(1).copied().unwrap_or(0)]).collect(),
        coefficients: p.coefficients.clone(),
        input_ranges_h: [r(0), r(1)],
    }
}

impl CalibrationDocument {
    /// A document for `calibration`, fitted on the joint's present `geometry`
    /// and `tank_capacitance_f`, wired as the estimator expects (circuit k on channel k).
    pub fn new(
        calibration: &JointCalibration,
        geometry: &JointGeometry,
        tank_capacitance_f: [f64; 4],
        provenance: Provenance,
        statistics: Statistics,
    ) -> Self {
        let half = |h: &HalfCalibration, a: &str, b: &str| HalfDocument {
            inputs: [a.to_string(), b.to_string()],
            u: poly_doc(&h.u),
            v: poly_doc(&h.v),
        };
        CalibrationDocument {
            format: FORMAT.to_string(),
            joint: String::new(),
            version: 0,
            content_hash: String::new(),
            created_at_us: 0,
            distal: half(&calibration.distal, CIRCUITS[0], CIRCUITS[1]),
            proximal: half(&calibration.proximal, CIRCUITS[2], CIRCUITS[3]),
            channel_map: CIRCUITS.iter().enumerate().map(|(i, c)| (c.to_string(), i)).collect(),
            tank_capacitance_f,
            geometry: geometry.clone(),
            provenance,
            statistics,
        }
    }

    /// Checks everything; returns the calibration and the LDC1614 channel of
    /// each circuit in the estimator's order ([L1a, L2a, L3b, L4b]).
    pub fn validate(&self) -> Result<(JointCalibration, [usize; 4]), DocumentError> {
        if self.format != FORMAT {
            return err(format!("format is {:?}; this server reads {FORMAT:?}", self.format));
        }
        if let Some(k) = self.channel_map.keys().find(|k| !CIRCUITS.contains(&k.as_str())) {
            return err(format!("channel_map names {k:?}, which is not a circuit (the circuits are {CIRCUITS:?})"));
        }
        let mut order = [0usize; 4];
        for (i, c) in CIRCUITS.iter().enumerate() {
            let ch = *self.channel_map.get(*c).ok_or_else(|| DocumentError(format!("channel_map has no entry for {c}")))?;
            if ch > 3 {
                return err(format!("channel_map maps {c} to channel {ch}; the LDC1614 has channels 0 to 3"));
            }
            if order[..i].contains(&ch) {
                return err(format!("channel_map maps {c} to channel {ch}, which another circuit already uses"));
            }
            order[i] = ch;
        }
        for (name, half, want) in
            [("distal", &self.distal, [CIRCUITS[0], CIRCUITS[1]]), ("proximal", &self.proximal, [CIRCUITS[2], CIRCUITS[3]])]
        {
            if half.inputs != want.map(String::from) {
                return err(format!("{name}.inputs is {:?}; the {name} half reads {want:?}", half.inputs));
            }
        }
        for (i, c) in self.tank_capacitance_f.iter().enumerate() {
            if !(c.is_finite() && (1e-12..=1e-6).contains(c)) {
                return err(format!("tank_capacitance_f[{i}] is {c} F; it must be 1 pF to 1 µF"));
            }
        }
        self.geometry.validate().map_err(|e| DocumentError(format!("geometry: {e}")))?;
        if let Some(r) = self.statistics.holdout_orientation_rmse_deg
            && !(r.is_finite() && r >= 0.0)
        {
            return err(format!("statistics.holdout_orientation_rmse_deg is {r}"));
        }
        let cal = JointCalibration {
            distal: HalfCalibration { u: check_poly("distal.u", &self.distal.u)?, v: check_poly("distal.v", &self.distal.v)? },
            proximal: HalfCalibration { u: check_poly("proximal.u", &self.proximal.u)?, v: check_poly("proximal.v", &self.proximal.v)? },
        };
        Ok((cal, order))
    }

    /// The content the hash covers, as canonical JSON: everything except the
    /// fields the server assigns (joint, version, hash, time).
    pub fn canonical_content(&self) -> String {
        let mut c = self.clone();
        c.joint.clear();
        c.version = 0;
        c.content_hash.clear();
        c.created_at_us = 0;
        serde_json::to_string(&c).unwrap_or_default()
    }

    /// The inductance range the calibration covers, per circuit (henries).
    pub fn inductance_range_h(&self) -> [RangeDocument; 4] {
        let join = |a: RangeDocument, b: RangeDocument| RangeDocument { min: a.min.min(b.min), max: a.max.max(b.max) };
        [
            join(self.distal.u.input_ranges_h[0], self.distal.v.input_ranges_h[0]),
            join(self.distal.u.input_ranges_h[1], self.distal.v.input_ranges_h[1]),
            join(self.proximal.u.input_ranges_h[0], self.proximal.v.input_ranges_h[0]),
            join(self.proximal.u.input_ranges_h[1], self.proximal.v.input_ranges_h[1]),
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Breaks one field of a document.
    type Breaker = fn(&mut CalibrationDocument);

    fn doc() -> CalibrationDocument {
        let g = JointGeometry::default();
        let (cal, _) = JointCalibration::from_model(&g).expect("model");
        CalibrationDocument::new(&cal, &g, [104e-12; 4], Provenance { method: "model".into(), ..Default::default() }, Statistics::default())
    }

    #[test]
    fn round_trips_through_json() {
        let d = doc();
        let json = serde_json::to_string_pretty(&d).expect("serialises");
        let back: CalibrationDocument = serde_json::from_str(&json).expect("parses");
        assert_eq!(back, d);
        let (cal, order) = back.validate().expect("valid");
        assert_eq!(order, [0, 1, 2, 3]);
        assert_eq!(cal, JointCalibration::from_model(&JointGeometry::default()).expect("model").0);
        // The hash covers the content, not the server's bookkeeping.
        let mut stored = d.clone();
        stored.version = 9;
        stored.joint = "elbow".into();
        assert_eq!(stored.canonical_content(), d.canonical_content());
        let mut changed = d.clone();
        changed.distal.u.coefficients[0] += 1e-12;
        assert_ne!(changed.canonical_content(), d.canonical_content());
    }

    #[test]
    fn every_fault_is_named() {
        let cases: Vec<(Breaker, &str)> = vec![
            (|d| d.format = "other/2".into(), "format"),
            (|d| d.distal.u.coefficients[3] = f64::NAN, "distal.u.coefficients[3] is not finite"),
            (|d| d.proximal.v.coefficients.pop().map(|_| ()).unwrap_or(()), "proximal.v.coefficients has 14 values for 15 terms"),
            (|d| d.distal.v.terms.truncate(10), "distal.v.terms has 10 terms"),
            (|d| d.distal.v.terms.swap(1, 2), "distal.v.terms[1]"),
            (|d| d.distal.u.degree = 12, "distal.u.degree is 12"),
            (|d| d.proximal.u.input_ranges_h[1] = RangeDocument { min: 2e-5, max: 1e-5 }, "proximal.u.input_ranges_h[1]"),
            (|d| d.proximal.u.input_ranges_h[0].min = -1e-6, "proximal.u.input_ranges_h[0]"),
            (|d| d.channel_map.insert("L5c".into(), 1).map(|_| ()).unwrap_or(()), "\"L5c\", which is not a circuit"),
            (|d| d.channel_map.remove("L3b").map(|_| ()).unwrap_or(()), "no entry for L3b"),
            (|d| d.channel_map.insert("L2a".into(), 0).map(|_| ()).unwrap_or(()), "L2a to channel 0, which another"),
            (|d| d.channel_map.insert("L4b".into(), 7).map(|_| ()).unwrap_or(()), "channel 7"),
            (|d| d.distal.inputs[0] = "L3b".into(), "distal.inputs"),
            (|d| d.tank_capacitance_f[2] = 0.0, "tank_capacitance_f[2]"),
            (|d| d.geometry.cable_length_m = -0.1, "geometry"),
            (|d| d.statistics.holdout_orientation_rmse_deg = Some(f64::INFINITY), "holdout_orientation_rmse_deg"),
        ];
        for (break_it, words) in cases {
            let mut d = doc();
            break_it(&mut d);
            let e = d.validate().expect_err(words).to_string();
            assert!(e.contains(words), "expected {words:?} in {e:?}");
        }
        assert!(serde_json::from_str::<CalibrationDocument>(r#"{"format": "x", "surprise": 1}"#).is_err());
    }
}
