//! The one terminal flag that decides whether opening a port resets an
//! Arduino: HUPCL.
//!
//! On Linux, opening a tty raises DTR, and an Uno's or Nano's DTR line
//! resets the ATmega328P through a capacitor: the reset is the rising edge,
//! so it happens only if DTR was low, that is, if the last close dropped it.
//! A close drops DTR when the tty's HUPCL flag is set, which is a USB-serial
//! port's default. The serialport crate cannot keep DTR low on open (its
//! `dtr_on_open` acts after the open), so the host clears HUPCL once it has
//! the port, and every later reconnection finds DTR still high: no reset.
//! A port whose termios still has HUPCL when opened was reset by that open.
//! The termios of a port outlives its closes for as long as the device
//! exists, so this holds across reconnections; a device that re-enumerates
//! starts with HUPCL set again, and its first open resets the board.

use std::os::fd::RawFd;

use nix::sys::termios::{ControlFlags, SetArg, tcgetattr, tcsetattr};

/// Whether the tty open as `fd` has HUPCL set (a pty master reads its slave's).
pub fn hupcl(fd: RawFd) -> std::io::Result<bool> {
    let t = tcgetattr(fd).map_err(std::io::Error::from)?;
    Ok(t.control_flags.contains(ControlFlags::HUPCL))
}

/// Sets or clears HUPCL on the tty open as `fd`, leaving every other flag.
pub fn set_hupcl(fd: RawFd, on: bool) -> std::io::Result<()> {
    let mut t = tcgetattr(fd).map_err(std::io::Error::from)?;
    t.control_flags.set(ControlFlags::HUPCL, on);
    tcsetattr(fd, SetArg::TCSANOW, &t).map_err(std::io::Error::from)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::os::fd::AsRawFd;

    /// The flag set through the slave is read back through the master, and it
    /// outlives the slave's close: what the board models rely on.
    #[test]
    fn hupcl_is_shared_with_the_master_and_outlives_a_close() {
        let (master, slave) = serialport::TTYPort::pair().expect("a pty");
        set_hupcl(slave.as_raw_fd(), true).expect("set");
        assert!(hupcl(master.as_raw_fd()).expect("read"));
        set_hupcl(slave.as_raw_fd(), false).expect("clear");
        drop(slave);
        assert!(!hupcl(master.as_raw_fd()).expect("read after close"));
    }
}
