//! What the two mock boards share: the emulated bridge's loop (pty.rs) and
//! the simavr bus's (firmware.rs) take the same control commands and serve
//! the same IMU on a pty of its own. Each board says how it carries out a
//! command ([`MockBoard`]); which plant change a command is, and how the IMU's
//! port is pumped, are written once here.

use std::io::{Read, Write};
use std::sync::mpsc;

use bellows_model::sim::SimJoint;
use nalgebra::UnitQuaternion;
use serialport::TTYPort;

use super::bridge::Faults;
use super::imu::MockImu;
use super::pty::{Control, Pty};
use crate::clock::Clock;

/// A running mock board, as the control commands act on it.
pub(crate) trait MockBoard {
    /// The simulated joint.
    fn joint_mut(&mut self) -> &mut SimJoint;
    /// The faults in force.
    fn faults(&self) -> &Faults;
    /// Replaces the faults.
    fn set_faults(&mut self, faults: Faults);
    /// Closes the bridge's pty now and makes a new one after `secs` (≥ 0).
    fn disconnect(&mut self, secs: f64);
    /// Resets the MCU, as a brown-out does.
    fn reset_bridge(&mut self);
    /// Resets the LDC1614, as a sag on its supply does.
    fn reset_chip(&mut self);
    /// Stops streaming without a word (the emulated bridge only: the
    /// firmware decides its streaming, and its control line refuses this).
    fn forget_stream(&mut self);
    /// Powers the board off and on.
    fn power_cycle(&mut self);
}

/// Carries out every control command waiting on `rx`; false once the mock
/// is told to stop (or its handle is gone).
pub(crate) fn take_controls(rx: &mpsc::Receiver<Option<Control>>, board: &mut impl MockBoard) -> bool {
    loop {
        match rx.try_recv() {
            Ok(None) | Err(mpsc::TryRecvError::Disconnected) => return false,
            Ok(Some(c)) => apply(board, c),
            Err(mpsc::TryRecvError::Empty) => return true,
        }
    }
}

fn apply(board: &mut impl MockBoard, c: Control) {
    match c {
        Control::SetFaults(f) => board.set_faults(f),
        // The plant refuses values outside its range, and the control line has already said so.
        Control::SetPayloadKg(kg) => {
            let _ = board.joint_mut().set_payload_kg(kg);
        }
        Control::SetTipForceN(f) => {
            let _ = board.joint_mut().set_tip_force_n(f);
        }
        Control::SetMetalBias(ch, x) => {
            let mut f = board.faults().clone();
            if let Some(m) = f.metal_bias.get_mut(ch) {
                *m = x;
                board.set_faults(f);
            }
        }
        Control::Disconnect(secs) => board.disconnect(secs.max(0.0)),
        Control::ResetBridge => board.reset_bridge(),
        Control::ResetChip => board.reset_chip(),
        Control::ForgetStream => board.forget_stream(),
        Control::PowerCycle => board.power_cycle(),
    }
}

/// The mock IMU on its own pty, answering whoever opens it.
pub(crate) struct ImuPort {
    imu: MockImu,
    pty: Pty,
    connected: bool,
}

impl ImuPort {
    pub(crate) fn new(pty: Pty) -> Self {
        ImuPort { imu: MockImu::new(), pty, connected: false }
    }

    /// Reads what the host sent, and answers and streams as the IMU does at
    /// `now_s` (the board's time) with the joint's `reading`. Says the bytes
    /// to `clock` (a mock clock settles on them); returns how many it could
    /// not write.
    pub(crate) fn pump(&mut self, now_s: f64, reading: UnitQuaternion<f64>, clock: &dyn Clock) -> u64 {
        let mut buf = [0u8; 1024];
        match self.pty.master.read(&mut buf) {
            Ok(n) if n > 0 => {
                self.connected = true;
                self.imu.receive(&buf[..n], now_s, reading);
            }
            // EIO: no process has the slave open.
            Err(e) if e.kind() != std::io::ErrorKind::TimedOut => {
                if self.connected {
                    clock.link_closed();
                }
                self.connected = false;
            }
            _ => {}
        }
        self.imu.poll(now_s, reading);
        let out = self.imu.take_output();
        if !self.connected || out.is_empty() {
            return 0;
        }
        match self.pty.master.write_all(&out) {
            Ok(()) => {
                clock.sent(out.len());
                0
            }
            Err(_) => out.len() as u64,
        }
    }

    /// Whether a host has the port open.
    pub(crate) fn connected(&self) -> bool {
        self.connected
    }

    /// The port, to wait on.
    pub(crate) fn master(&self) -> &TTYPort {
        &self.pty.master
    }

    /// When the IMU next has something to send, in the board's time.
    pub(crate) fn next_deadline_s(&self) -> f64 {
        self.imu.next_deadline_s()
    }
}
