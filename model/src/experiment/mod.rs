//! The paper's experiments (Section IV) on the simulated joint, in virtual time.
//!
//! Every experiment here runs the same pure code the server runs — the
//! estimator, the fit, the controller — against [`crate::sim`], stepping the
//! plant at [`PHYSICS_DT_S`] and reading the sensor the way the host does
//! (an LDC1614 code with conversion noise → frequency → inductance with the
//! *nominal* tank capacitance). The plant's inductances are computed exactly
//! at every reading: no interpolant stands between the plant and the sensor.
//!
//! - [`calibrate`]: Section IV-A, Table III.
//! - [`track`]: Section IV-C, Table V.
//! - [`lateral`]: Section IV-B, Table IV.
//! - [`robustness`]: beyond the paper, which error source matters.

pub mod calibrate;
pub mod lateral;
mod rig;
pub mod robustness;
pub mod stats;
pub mod track;

pub use rig::{PHYSICS_DT_S, READOUT, Reading, Rig};
