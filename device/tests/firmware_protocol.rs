//! The firmware's C keeps the protocol's codes and lengths a second time
//! (`firmware/bridge/protocol.h`, the length table and the send buffers in
//! `bridge.c`). This test parses them and holds every code and payload
//! length against the Rust messages, as a generated dictionary would.

use std::collections::BTreeMap;
use std::path::Path;

use bellows_device::protocol::message::{
    BridgeMessage, HostMessage, PROTOCOL_VERSION, Sample, Status, StatusScope, error_code, reset_cause,
};

fn firmware_file(name: &str) -> String {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("../firmware/bridge").join(name);
    std::fs::read_to_string(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

/// `#define NAME VALUE` lines whose value is a plain number.
fn defines(text: &str) -> BTreeMap<String, u32> {
    text.lines()
        .filter_map(|l| {
            let mut w = l.split_whitespace();
            (w.next()? == "#define").then_some(())?;
            let (name, value) = (w.next()?, w.next()?);
            let v = match value.strip_prefix("0x") {
                Some(hex) => u32::from_str_radix(hex, 16).ok()?,
                None => value.parse().ok()?,
            };
            Some((name.to_string(), v))
        })
        .collect()
}

/// The C name of a message: `MSG_` and its variant in upper snake case.
fn c_name(variant: &str) -> String {
    let mut s = String::from("MSG_");
    for (i, c) in variant.chars().enumerate() {
        if c.is_ascii_uppercase() && i > 0 {
            s.push('_');
        }
        s.push(c.to_ascii_uppercase());
    }
    s
}

fn variant(debug: &str) -> &str {
    debug.split(|c: char| !c.is_ascii_alphanumeric()).next().unwrap_or(debug)
}

fn host_messages() -> Vec<HostMessage> {
    vec![
        HostMessage::Identify,
        HostMessage::WriteRegister { addr: 0x08, value: 0x0300 },
        HostMessage::ReadRegister { addr: 0x7F },
        HostMessage::StartStream { period_us: 2000, dwell_ns: 500_000 },
        HostMessage::StopStream,
        HostMessage::SetOutputs { counts: [1, 2, 3, 4] },
        HostMessage::Heartbeat,
        HostMessage::ConfigureWatchdog { timeout_ms: 250, safe_counts: [0; 4] },
        HostMessage::GetStatus,
        HostMessage::SelectChip { i2c_address: 0x2A },
        HostMessage::ReadDac,
        HostMessage::PersistDacSafe,
        HostMessage::ScanBus,
    ]
}

fn bridge_messages() -> Vec<BridgeMessage> {
    vec![
        BridgeMessage::IdentifyReply { protocol_version: 2, firmware: [0, 2, 0], capabilities: 7, clock_hz: 40_000_000, channels: 4 },
        BridgeMessage::RegisterValue { addr: 0x7F, value: 0x3055 },
        BridgeMessage::Sample(Sample { sample_seq: 1, time_us: 2, status: 0x4F, data: [1; 4], flags: 0 }),
        BridgeMessage::Ack { for_seq: 1, for_type: 6 },
        BridgeMessage::Error { for_seq: 1, for_type: 6, code: 4, detail: 0 },
        // The firmware sends the status with its scope fields (44 bytes); the host also reads 31.
        BridgeMessage::Status(Status { scope: Some(StatusScope::default()), ..Status::default() }),
        BridgeMessage::Boot { protocol_version: 2, firmware: [0, 2, 0], reset_cause: 1, reset_flags: 1, boot_count: 1 },
        BridgeMessage::DacState { bytes: [0; 24] },
        BridgeMessage::BusScan { present: 7, dac_address: 0x60 },
    ]
}

#[test]
fn every_message_code_is_the_firmwares() {
    let h = defines(&firmware_file("protocol.h"));
    assert_eq!(h.get("PROTOCOL_VERSION"), Some(&u32::from(PROTOCOL_VERSION)));
    let mut rust: BTreeMap<String, u8> = BTreeMap::new();
    for m in host_messages() {
        rust.insert(c_name(variant(&format!("{m:?}"))), m.kind());
    }
    for m in bridge_messages() {
        rust.insert(c_name(variant(&format!("{m:?}"))), m.kind());
    }
    let c: BTreeMap<String, u8> = h.iter().filter(|(k, _)| k.starts_with("MSG_")).map(|(k, v)| (k.clone(), *v as u8)).collect();
    assert_eq!(rust, c, "message codes: Rust against protocol.h");
}

#[test]
fn every_error_and_reset_code_is_the_firmwares() {
    let h = defines(&firmware_file("protocol.h"));
    let c_errors: BTreeMap<u8, String> = h.iter().filter_map(|(k, v)| Some((*v as u8, k.strip_prefix("ERR_")?.to_string()))).collect();
    let rust_errors: BTreeMap<u8, String> = (0..=255u8).filter_map(|c| Some((c, error_code::name(c)?.to_string()))).collect();
    assert_eq!(rust_errors, c_errors, "error codes: Rust against protocol.h");
    let c_resets: BTreeMap<u8, String> = h.iter().filter_map(|(k, v)| Some((*v as u8, k.strip_prefix("RESET_")?.to_lowercase()))).collect();
    let rust_resets: BTreeMap<u8, String> = (0..=255u8).filter_map(|c| Some((c, reset_cause::name(c)?.to_string()))).collect();
    assert_eq!(rust_resets, c_resets, "reset causes: Rust against protocol.h");
}

#[test]
fn every_host_payload_length_is_the_firmwares() {
    let bridge = firmware_file("bridge.c");
    let table = &bridge[bridge.find("want_len[] = {").expect("the firmware's length table")..];
    let table = &table[..table.find("};").expect("the table's end")];
    let c: BTreeMap<String, usize> = table
        .split(',')
        .filter_map(|entry| {
            let (k, v) = entry.split_once('=')?;
            // The designator after any preprocessor line before it.
            let name = k.rsplit('[').next()?.trim_end().trim_end_matches(']').trim();
            let len = v.trim().parse().ok()?;
            name.starts_with("MSG_").then(|| (name.to_string(), len))
        })
        .collect();
    let rust: BTreeMap<String, usize> = host_messages().iter().map(|m| (c_name(variant(&format!("{m:?}"))), m.payload().len())).collect();
    assert_eq!(rust, c, "host payload lengths: Rust against bridge.c's want_len");
}

#[test]
fn every_bridge_payload_length_is_the_firmwares() {
    let bridge = firmware_file("bridge.c");
    let mut c = BTreeMap::new();
    for (at, _) in bridge.match_indices("uart_send(MSG_") {
        let call = &bridge[at + "uart_send(".len()..];
        let args: Vec<&str> = call[..call.find(')').expect("the call's end")].split(',').map(str::trim).collect();
        let (name, buf) = (args[0], args[1]);
        assert_eq!(args[2], format!("sizeof {buf}"), "{name} is sent with its buffer's size");
        // The buffer's declaration nearest before the call.
        let decl = format!("uint8_t {buf}[");
        let d = bridge[..at].rfind(&decl).unwrap_or_else(|| panic!("{name}: no declaration of {buf}"));
        let len: usize = bridge[d + decl.len()..].split(']').next().and_then(|n| n.trim().parse().ok()).expect("a literal length");
        c.insert(name.to_string(), len);
    }
    let rust: BTreeMap<String, usize> = bridge_messages().iter().map(|m| (c_name(variant(&format!("{m:?}"))), m.payload().len())).collect();
    assert_eq!(rust, c, "bridge payload lengths: Rust against bridge.c's send buffers");
}
