//! The model layer's error type.

use thiserror::Error;

/// What can go wrong in the pure maths: always bad input, never I/O.
///
/// Every variant names the offending quantity so that a caller several layers
/// up (a gRPC handler, the CLI) can pass the message on unchanged.
#[derive(Debug, Clone, PartialEq, Error)]
#[non_exhaustive]
pub enum ModelError {
    /// One of a calibration's polynomial fits failed.
    #[error("{polynomials} fit failed: {source}")]
    Fit {
        /// Which polynomials, e.g. "TwoVariable { degree: 4 }".
        polynomials: String,
        /// Why.
        #[source]
        source: Box<ModelError>,
    },
    /// A value that must be finite was NaN or infinite.
    #[error("{what} is not finite ({value})")]
    NotFinite {
        /// Which quantity, e.g. "u_rad".
        what: &'static str,
        /// The value received.
        value: f64,
    },
    /// A value that must be strictly positive was zero or negative.
    #[error("{what} must be positive, got {value}")]
    NotPositive {
        /// Which quantity, e.g. "loop radius".
        what: &'static str,
        /// The value received.
        value: f64,
    },
    /// A direction that must be a unit vector was not.
    #[error("{what} must be a unit vector, its norm is {norm}")]
    NotUnit {
        /// Which vector, e.g. "normal of loop 2".
        what: &'static str,
        /// Its Euclidean norm.
        norm: f64,
    },
    /// Two loops touch or intersect, so their mutual inductance is singular.
    #[error("loops are too close for a finite mutual inductance (closest approach {distance_m} m)")]
    LoopsTooClose {
        /// Smallest distance found between the two filaments, in metres.
        distance_m: f64,
    },
    /// A numerical integral did not reach its tolerance.
    #[error("{what} did not converge after {evaluations} evaluations (last change {last_change:e})")]
    NoConvergence {
        /// Which integral.
        what: &'static str,
        /// How many integrand evaluations were spent.
        evaluations: usize,
        /// Relative change between the last two refinements.
        last_change: f64,
    },
    /// A geometry parameter is out of its meaningful range.
    #[error("invalid geometry: {0}")]
    Geometry(String),
    /// A regression was asked for with too few samples for its terms.
    #[error("{samples} samples cannot determine {terms} polynomial terms")]
    TooFewSamples {
        /// Samples supplied.
        samples: usize,
        /// Terms to be determined.
        terms: usize,
    },
    /// A regression's design matrix is rank deficient.
    #[error("regression is singular: term {term} is a linear combination of the others (inputs may be constant or duplicated)")]
    Singular {
        /// Index of the first term found dependent.
        term: usize,
    },
    /// Input arrays of a regression or evaluation do not fit together.
    #[error("dimension mismatch: {0}")]
    Dimension(String),
    /// A pose outside the joint's meaningful range (e.g. a bend past 180°).
    #[error("{what} is out of range: {value} (allowed {min} to {max})")]
    OutOfRange {
        /// Which quantity.
        what: &'static str,
        /// The value received.
        value: f64,
        /// Lower bound.
        min: f64,
        /// Upper bound.
        max: f64,
    },
}

/// Shorthand for results of the model layer.
pub type Result<T, E = ModelError> = std::result::Result<T, E>;

/// Checks that `value` is finite, naming it in the error.
pub(crate) fn finite(what: &'static str, value: f64) -> Result<f64> {
    if value.is_finite() { Ok(value) } else { Err(ModelError::NotFinite { what, value }) }
}

/// Checks that `value` is finite and strictly positive.
pub(crate) fn positive(what: &'static str, value: f64) -> Result<f64> {
    finite(what, value)?;
    if value > 0.0 { Ok(value) } else { Err(ModelError::NotPositive { what, value }) }
}
