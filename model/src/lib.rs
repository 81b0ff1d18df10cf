//! # bellows-model
//!
//! The pure mathematics of an inductance-sensed, bellows-driven continuum
//! joint, after Felt et al., "An Inductance-Based Sensing System for
//! Bellows-Driven Continuum Joints in Soft Robots" (the paper). No I/O, no
//! async: every function here is deterministic and cheap to test.
//!
//! Layout:
//! - [`kinematics`]: constant-curvature sections (Eq. 1–3) and the two-half joint.
//! - [`inductance`]: self and mutual inductance of the coils (Eq. 4–7), LC tanks.
//! - [`geometry`]: the joint and circuit dimensions as one value.
//!
//! All quantities are SI: metres, radians, henries, hertz, pascals, seconds.
//!
//! ```
//! use bellows_model::{geometry::JointGeometry, inductance, kinematics::Bend};
//! let g = JointGeometry::default();
//! let l = inductance::section_inductances(&g, Bend { u_rad: 0.0, v_rad: 0.2 }).unwrap();
//! assert!(l[0] > l[2]); // bellows 1 shortens, its coils close up
//! ```

pub mod cantilever;
pub mod control;
pub mod design;
pub mod document;
pub mod drawing;
pub mod error;
pub mod estimator;
pub mod experiment;
pub mod fit;
pub mod geometry;
pub mod inductance;
pub mod kinematics;
pub mod paper;
pub mod plausibility;
pub mod sim;

pub use error::{ModelError, Result};
