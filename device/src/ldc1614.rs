//! The LDC1614 driver, run on the host through the bridge's register
//! passthrough, so that the host owns the chip's configuration.

pub mod config;
pub mod convert;
pub mod drive;
pub mod registers;

pub use config::{ChannelConfig, ClockSource, Deglitch, LdcConfig};
pub use convert::{ChannelReading, Quality, convert};

use crate::error::DeviceError;
use registers as reg;

/// Register access to one LDC1614 (the bridge passthrough, or an emulated chip).
pub trait RegisterBus {
    /// Writes a register.
    fn write_register(&mut self, addr: u8, value: u16) -> impl std::future::Future<Output = Result<(), DeviceError>> + Send;
    /// Reads a register.
    fn read_register(&mut self, addr: u8) -> impl std::future::Future<Output = Result<u16, DeviceError>> + Send;
    /// Waits `seconds` (real or simulated time, as the bus lives in).
    fn wait(&mut self, seconds: f64) -> impl std::future::Future<Output = ()> + Send;
}

/// Checks MANUFACTURER_ID and DEVICE_ID; refuses anything but an LDC1614.
pub async fn check_identity(bus: &mut impl RegisterBus) -> Result<(), DeviceError> {
    let manufacturer = bus.read_register(reg::MANUFACTURER_ID).await?;
    let device = bus.read_register(reg::DEVICE_ID).await?;
    if manufacturer != reg::TI_MANUFACTURER_ID || device != reg::LDC1614_DEVICE_ID {
        return Err(DeviceError::WrongDevice { manufacturer, device });
    }
    Ok(())
}

/// Software reset; the chip wakes in sleep mode with reset values.
pub async fn reset(bus: &mut impl RegisterBus) -> Result<(), DeviceError> {
    bus.write_register(reg::RESET_DEV, 0x8000).await?;
    // The datasheet gives no time; the chip answers I²C again immediately.
    bus.wait(1e-3).await;
    Ok(())
}

/// Identity check, reset, and the full configuration with CONFIG written last.
pub async fn configure(bus: &mut impl RegisterBus, config: &LdcConfig) -> Result<(), DeviceError> {
    let writes = config.register_writes()?;
    check_identity(bus).await?;
    reset(bus).await?;
    for (addr, value) in writes {
        bus.write_register(addr, value).await?;
    }
    Ok(())
}

/// How long the chip's amplitude control is given before INIT_IDRIVE is read, seconds.
pub const DRIVE_SETTLE_S: f64 = 0.1;

/// Reads of INIT_IDRIVE that must agree before a code is kept.
const IDRIVE_READS_AGREE: usize = 2;

/// Channel `ch`'s INIT_IDRIVE once two reads, a few sets apart, agree: the
/// amplitude loop may still be stepping when the first is read. Refused
/// after eight reads without two in a row alike.
async fn settled_idrive(bus: &mut impl RegisterBus, ch: usize, set_period_s: f64) -> Result<u16, DeviceError> {
    let mut last = None;
    let mut alike = 0;
    for _ in 0..8 {
        let code = (bus.read_register(reg::drive_current(ch)).await? >> 6) & 0x1F;
        alike = if last == Some(code) { alike + 1 } else { 1 };
        if alike >= IDRIVE_READS_AGREE {
            return Ok(code);
        }
        last = Some(code);
        bus.wait(4.0 * set_period_s).await;
    }
    Err(DeviceError::InvalidArgument(format!(
        "channel {ch}: the chip's amplitude control did not settle (INIT_IDRIVE changed between every two reads); check the coil and its tank"
    )))
}

/// Drive-current auto-calibration (DS-A §8.1.5.2): run once with automatic
/// amplitude control, read the chip's INIT_IDRIVE per channel, and return a
/// configuration with those IDRIVE values. The chip is left in sleep.
pub async fn calibrate_drive_current(bus: &mut impl RegisterBus, config: &LdcConfig) -> Result<LdcConfig, DeviceError> {
    configure(bus, config).await?;
    let active = config.config_active();
    // Into sleep, then amplitude control on (RP_OVERRIDE off, AUTO_AMP on), then wake.
    bus.write_register(reg::CONFIG, active | reg::config::SLEEP_MODE_EN).await?;
    let auto = (active & !(reg::config::RP_OVERRIDE_EN | reg::config::AUTO_AMP_DIS)) | reg::config::SLEEP_MODE_EN;
    bus.write_register(reg::CONFIG, auto).await?;
    bus.write_register(reg::CONFIG, auto & !reg::config::SLEEP_MODE_EN).await?;
    // Wake-up (16 384/f_INT) plus time for the amplitude loop to settle: at
    // least DRIVE_SETTLE_S, as Klipper's ldc1612 driver waits, and never less
    // than a few sets.
    bus.wait((16_384.0 / 35e6 + 4.0 * config.set_period_s()).max(DRIVE_SETTLE_S)).await;
    let mut out = *config;
    for ch in 0..4 {
        out.channels[ch].idrive = settled_idrive(bus, ch, config.set_period_s()).await?;
    }
    bus.write_register(reg::CONFIG, active | reg::config::SLEEP_MODE_EN).await?;
    out.validate()?;
    Ok(out)
}
