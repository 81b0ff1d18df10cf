//! Prints the byte-level example of every bridge message for docs/bridge-protocol.md.

use bellows_device::protocol::message::{capability, error_code, reset_cause};
use bellows_device::protocol::{BridgeMessage, HostMessage, Sample, Status, StatusScope, encode_bridge, encode_host};

fn hex(b: &[u8]) -> String {
    b.iter().map(|x| format!("{x:02X}")).collect::<Vec<_>>().join(" ")
}

fn main() {
    let host = [
        HostMessage::Identify,
        HostMessage::WriteRegister { addr: 0x1A, value: 0x1601 },
        HostMessage::ReadRegister { addr: 0x7F },
        HostMessage::StartStream { period_us: 2036, dwell_ns: 509_125 },
        HostMessage::StopStream,
        HostMessage::SetOutputs { counts: [21140, 21140, 21140, 21140] },
        HostMessage::Heartbeat,
        HostMessage::ConfigureWatchdog { timeout_ms: 250, safe_counts: [0; 4] },
        HostMessage::GetStatus,
        HostMessage::SelectChip { i2c_address: 0x2A },
        HostMessage::ReadDac,
        HostMessage::PersistDacSafe,
        HostMessage::ScanBus,
    ];
    for (seq, m) in host.iter().enumerate() {
        let mut out = Vec::new();
        encode_host(m, seq as u16 + 1, &mut out);
        println!("| host | {:?} | seq {} | `{}` | `{}` |", m, seq + 1, hex(&m.payload()), hex(&out));
    }
    let bridge = [
        BridgeMessage::IdentifyReply {
            protocol_version: 2,
            firmware: [0, 2, 0],
            capabilities: capability::LDC1614 | capability::REGULATORS | capability::OUTPUT_WATCHDOG,
            clock_hz: 1_000_000,
            channels: 4,
        },
        BridgeMessage::RegisterValue { addr: 0x7F, value: 0x3055 },
        BridgeMessage::Sample(Sample {
            sample_seq: 42,
            time_us: 1_234_567,
            status: 0x004F,
            data: [0x0209_2C4C, 0x0208_F1D3, 0x0209_0A11, 0x0209_1B7E],
            flags: 0,
        }),
        BridgeMessage::Ack { for_seq: 2, for_type: 0x02 },
        BridgeMessage::Error { for_seq: 3, for_type: 0x03, code: error_code::I2C, detail: 0x1D },
        BridgeMessage::Status(Status {
            time_us: 1_300_000,
            buffered: 0,
            overflows: 0,
            i2c_errors: 0,
            rx_errors: 1,
            watchdog_tripped: 0,
            outputs: [21140; 4],
            // 0.2 MPa read back through each regulator's monitor: 330 of 1023, scaled to 16 bits.
            monitors: [330 << 6; 4],
            scope: Some(StatusScope {
                int0_edges: 650,
                sets_read: 640,
                intb_low: 0,
                register_read_ticks: 268,
                edge_to_last_read_max_us: 1210,
            }),
        }),
        BridgeMessage::Boot {
            protocol_version: 2,
            firmware: [0, 2, 0],
            reset_cause: reset_cause::WATCHDOG_FIRMWARE,
            reset_flags: 0,
            boot_count: 3,
        },
        BridgeMessage::DacState {
            bytes: [
                0xC0, 0x90, 0x00, 0xC0, 0x90, 0x00, 0xD0, 0x90, 0x00, 0xD0, 0x90, 0x00, 0xE0, 0x90, 0x00, 0xE0, 0x90, 0x00, 0xF0, 0x90,
                0x00, 0xF0, 0x90, 0x00,
            ],
        },
        BridgeMessage::BusScan { present: 0b101, dac_address: 0x60 },
    ];
    for (seq, m) in bridge.iter().enumerate() {
        let mut out = Vec::new();
        encode_bridge(m, seq as u16 + 100, &mut out);
        println!("| bridge | {:?} | seq {} | `{}` | `{}` |", m, seq + 100, hex(&m.payload()), hex(&out));
    }
}
