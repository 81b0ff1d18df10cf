//! Recording runs on a joint: the one place a run starts and stops, used by
//! the run, control and calibration services alike.

use tracing::info;

use crate::error::ServerError;
use crate::joint::JointRuntime;
use crate::store::writer::Writer;
use crate::store::{RunState, Store};

/// The joint's configuration as a run keeps it (JSON): what the run was recorded with.
pub fn snapshot(j: &JointRuntime) -> String {
    serde_json::json!({
        "name": j.config().name,
        "device": format!("{:?}", j.config().device),
        "baud": j.config().baud,
        "geometry": j.config().geometry,
        "tank_capacitance_f": j.config().tank_capacitance_f,
        "ldc": j.link().ldc_config(),
        "regulators": j.config().regulators,
        "arm_length_m": j.config().arm_length_m,
        // The simulated joint's payload (none known for a real one): the MCAP export draws it.
        "payload_kg": j.config().payload_kg(),
    })
    .to_string()
}

/// Starts recording a run on `j`; FAILED_PRECONDITION if it already records one.
pub async fn start_recording(store: &Store, j: &JointRuntime, label: &str, notes: &str, who: &str) -> Result<i64, ServerError> {
    crate::limits::chars("the run label", label, crate::limits::LABEL_MAX_CHARS)?;
    crate::limits::bytes("the run notes", notes, crate::limits::NOTES_MAX_BYTES)?;
    if let Some(active) = j.recording() {
        return Err(ServerError::FailedPrecondition(format!("joint {} is already recording run {active}", j.config().name)));
    }
    let cal = j.calibration().version;
    let id = store.start_run(&j.config().name, label, notes, who, cal, &snapshot(j)).await?;
    j.set_recording(Some(id));
    info!(run = id, joint = %j.config().name, by = %who, label, "run started");
    Ok(id)
}

/// Stops recording run `id` on `j`: no new samples, the recorded ones
/// committed, the run ended in `state`.
pub async fn stop_recording(store: &Store, writer: &Writer, j: &JointRuntime, id: i64, state: RunState) -> Result<(), ServerError> {
    if j.recording() == Some(id) {
        j.set_recording(None);
    }
    writer.flush().await?;
    store.end_run(id, state).await?;
    info!(run = id, joint = %j.config().name, state = state.as_str(), "run ended");
    Ok(())
}
