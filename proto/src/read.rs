//! `bellows.v1.ReadRunResponse`, written by hand so that the server can send
//! samples it has already encoded.
//!
//! A row read sends 500 RunSamples a message. Built as prost structs, each
//! sample is seven lists and up to five strings, allocated on a heavy-work
//! thread, encoded on a runtime worker (one pass for the lengths, one for
//! the bytes) and freed there; glibc's allocator then spends as long moving
//! memory between the threads' arenas as the encoding takes. Instead the
//! server encodes each sample straight from its [`Row`] as it reads it, on
//! the heavy-work thread, into [`EncodedSamples`], and the message carries
//! those bytes. On the wire they are field 1's entries, byte for byte what
//! prost writes for `row.into_sample()` (tested below, for every field of
//! RunSample in the descriptor), so a client decodes them into `samples` as
//! usual. docs/performance.md measures the difference.
//!
//! Apart from the encoded samples this is the type prost generates from
//! runs.proto, and its `Message` impl is the one prost-derive would write,
//! through the same `prost::encoding` functions.

use prost::Message;
use prost::bytes::{Buf, BufMut};
use prost::encoding::{DecodeContext, WireType};

use crate::columns::Row;
use crate::v1::{RunColumns, RunSample};

/// Field numbers of `ReadRunResponse` in runs.proto.
const SAMPLES: u32 = 1;
const COLUMNS: u32 = 2;

/// A batch of a run read: rows in `samples` (with any already encoded in
/// `encoded`, sent after them), or a columnar batch in `columns`.
#[derive(Clone, PartialEq, Default, Debug)]
pub struct ReadRunResponse {
    /// Many samples per message: one message per sample would cost a gRPC frame each.
    pub samples: Vec<RunSample>,
    /// Instead of `samples`, when the request asked for columnar.
    pub columns: Option<RunColumns>,
    /// Samples a server encoded as it read them; a decoded message has none
    /// (they are in `samples`).
    pub encoded: EncodedSamples,
}

/// Samples encoded as `ReadRunResponse.samples` entries (key, length,
/// RunSample), in order.
#[derive(Clone, PartialEq, Default, Debug)]
pub struct EncodedSamples {
    bytes: Vec<u8>,
    count: usize,
    /// One sample's fields, before their length is known.
    body: Vec<u8>,
}

impl EncodedSamples {
    /// Appends one sample's entry, as prost would encode `row.into_sample()`.
    pub fn push_row(&mut self, row: &Row) {
        self.body.clear();
        encode_sample(row, &mut self.body);
        // Field 1, length-delimited.
        key(&mut self.bytes, SAMPLES, LEN);
        varint(&mut self.bytes, self.body.len() as u64);
        self.bytes.extend_from_slice(&self.body);
        self.count += 1;
    }

    /// How many samples it holds.
    pub fn len(&self) -> usize {
        self.count
    }

    /// Whether it holds none.
    pub fn is_empty(&self) -> bool {
        self.count == 0
    }
}

// Protobuf's wire types.
const VARINT: u32 = 0;
const FIXED64: u32 = 1;
const LEN: u32 = 2;

fn varint(out: &mut Vec<u8>, mut v: u64) {
    while v >= 0x80 {
        out.push((v as u8) | 0x80);
        v >>= 7;
    }
    out.push(v as u8);
}

fn varint_len(v: u64) -> usize {
    // 7 bits a byte; 0 takes one.
    (64 - (v | 1).leading_zeros() as usize).div_ceil(7)
}

fn key(out: &mut Vec<u8>, tag: u32, wire_type: u32) {
    varint(out, u64::from(tag << 3 | wire_type));
}

fn uint(out: &mut Vec<u8>, tag: u32, v: u64) {
    if v != 0 {
        key(out, tag, VARINT);
        varint(out, v);
    }
}

fn double(out: &mut Vec<u8>, tag: u32, v: f64) {
    // proto3 leaves a zero out, and -0.0 == 0.0 (as prost tests it).
    if v != 0.0 {
        key(out, tag, FIXED64);
        out.extend_from_slice(&v.to_le_bytes());
    }
}

fn doubles(out: &mut Vec<u8>, tag: u32, v: &[f64]) {
    if !v.is_empty() {
        key(out, tag, LEN);
        varint(out, 8 * v.len() as u64);
        for x in v {
            out.extend_from_slice(&x.to_le_bytes());
        }
    }
}

fn uints(out: &mut Vec<u8>, tag: u32, v: &[u32]) {
    if !v.is_empty() {
        key(out, tag, LEN);
        varint(out, v.iter().map(|&x| varint_len(u64::from(x))).sum::<usize>() as u64);
        for &x in v {
            varint(out, u64::from(x));
        }
    }
}

fn texts(out: &mut Vec<u8>, tag: u32, v: &[String]) {
    // Each entry is written, the empty ones too.
    for t in v {
        key(out, tag, LEN);
        varint(out, t.len() as u64);
        out.extend_from_slice(t.as_bytes());
    }
}

/// A list RunSample leaves empty when the row has none.
fn opt<T, const N: usize>(v: &Option<[T; N]>) -> &[T] {
    v.as_ref().map_or(&[], |a| &a[..])
}

fn opt_bool(out: &mut Vec<u8>, tag: u32, v: Option<bool>) {
    if let Some(b) = v {
        key(out, tag, VARINT);
        out.push(u8::from(b));
    }
}

/// RunSample's fields in tag order, as prost writes them (runs.proto has the numbers).
fn encode_sample(r: &Row, out: &mut Vec<u8>) {
    uint(out, 1, r.sequence);
    // int64 is the two's complement as a varint.
    uint(out, 2, r.acquired_time_us as u64);
    doubles(out, 3, &r.inductance_h);
    double(out, 4, r.distal_u_rad);
    double(out, 5, r.distal_v_rad);
    double(out, 6, r.proximal_u_rad);
    double(out, 7, r.proximal_v_rad);
    uints(out, 8, opt(&r.raw));
    uints(out, 9, opt(&r.quality));
    uint(out, 10, u64::from(r.status));
    double(out, 11, r.setpoint_u_rad);
    double(out, 12, r.setpoint_v_rad);
    doubles(out, 13, opt(&r.pressures_pa));
    doubles(out, 14, opt(&r.imu_quaternion));
    double(out, 15, r.t_s);
    doubles(out, 16, &r.frequency_hz);
    double(out, 17, r.overall_u_rad);
    double(out, 18, r.overall_v_rad);
    doubles(out, 19, opt(&r.tip_position_m));
    double(out, 20, r.lateral_displacement_x_m);
    double(out, 21, r.lateral_displacement_y_m);
    doubles(out, 23, opt(&r.imu_bend_rad));
    doubles(out, 24, opt(&r.pressures_ack_pa));
    texts(out, 25, &r.channel_flags);
    if r.valid {
        key(out, 26, VARINT);
        out.push(1);
    }
    texts(out, 27, &r.invalid_reasons);
    opt_bool(out, 28, r.held);
    opt_bool(out, 29, r.outside_calibrated_range);
    opt_bool(out, 30, r.model_default_calibration);
    uint(out, 31, u64::from(r.calibration));
}

impl Message for ReadRunResponse {
    fn encode_raw(&self, buf: &mut impl BufMut) {
        for s in &self.samples {
            prost::encoding::message::encode(SAMPLES, s, buf);
        }
        buf.put_slice(&self.encoded.bytes);
        if let Some(c) = &self.columns {
            prost::encoding::message::encode(COLUMNS, c, buf);
        }
    }

    fn merge_field(&mut self, tag: u32, wire_type: WireType, buf: &mut impl Buf, ctx: DecodeContext) -> Result<(), prost::DecodeError> {
        match tag {
            SAMPLES => {
                if self.samples.is_empty() {
                    // The first sample: make room for the rest at once, rather
                    // than growing the list (and copying its samples) nine
                    // times over a 500-sample message.
                    self.samples.reserve(1 + entries_after(buf.chunk()));
                }
                prost::encoding::message::merge_repeated(wire_type, &mut self.samples, buf, ctx).map_err(|mut e| {
                    e.push("ReadRunResponse", "samples");
                    e
                })
            }
            COLUMNS => {
                prost::encoding::message::merge(wire_type, self.columns.get_or_insert_with(Default::default), buf, ctx).map_err(|mut e| {
                    e.push("ReadRunResponse", "columns");
                    e
                })
            }
            _ => prost::encoding::skip_field(wire_type, tag, buf, ctx),
        }
    }

    fn encoded_len(&self) -> usize {
        prost::encoding::message::encoded_len_repeated(SAMPLES, &self.samples)
            + self.encoded.bytes.len()
            + self.columns.as_ref().map_or(0, |c| prost::encoding::message::encoded_len(COLUMNS, c))
    }

    fn clear(&mut self) {
        self.samples.clear();
        self.columns = None;
        self.encoded = EncodedSamples::default();
    }
}

/// How many `samples` entries follow the one that starts `buf` (after its
/// key), as far as `buf` goes: a count of keys and lengths, reading no
/// sample, and stopping at anything else.
fn entries_after(mut buf: &[u8]) -> usize {
    let mut n = 0;
    loop {
        let Ok(len) = prost::encoding::decode_varint(&mut buf) else { return n };
        let Some(rest) = usize::try_from(len).ok().and_then(|l| buf.get(l..)) else { return n };
        buf = rest;
        match buf {
            // The key of field 1, length-delimited.
            [0x0A, tail @ ..] => {
                buf = tail;
                n += 1;
            }
            _ => return n,
        }
    }
}

impl ReadRunResponse {
    /// A message of already encoded samples, which `encoded` is left
    /// without (but with room for as many again, since a read's batches are
    /// alike).
    pub fn of_encoded(encoded: &mut EncodedSamples) -> Self {
        let next = EncodedSamples { bytes: Vec::with_capacity(encoded.bytes.len()), count: 0, body: std::mem::take(&mut encoded.body) };
        ReadRunResponse { encoded: std::mem::replace(encoded, next), ..Default::default() }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(seq: u64, flagged: bool) -> Row {
        Row {
            sequence: seq,
            acquired_time_us: 1_800_000_000_000_000 + seq as i64 * 1000,
            t_s: seq as f64 * 1e-3,
            status: 0x4F,
            raw: Some([1, 2, 3, 4]),
            quality: Some([0, if flagged { 0x40 } else { 0 }, 0, 0]),
            frequency_hz: [4.4e6, f64::NAN, 4.5e6, 4.4e6],
            inductance_h: [1.24e-5, f64::NAN, 1.2e-5, 1.23e-5],
            channel_flags: if flagged {
                [String::new(), "code_zero".into(), String::new(), "amplitude|stale".into()]
            } else {
                Default::default()
            },
            distal_u_rad: -0.24,
            distal_v_rad: 0.17,
            proximal_u_rad: 0.15,
            proximal_v_rad: if seq == 1 { -0.0 } else { -0.07 },
            overall_u_rad: 0.1,
            overall_v_rad: 0.2,
            tip_position_m: flagged.then_some([0.01, 0.02, 0.19]),
            lateral_displacement_x_m: 0.01,
            lateral_displacement_y_m: 0.02,
            calibration: 3,
            valid: !flagged,
            invalid_reasons: if flagged { vec!["channel 1 rejected: code_zero".into()] } else { vec![] },
            held: flagged.then_some(false),
            outside_calibrated_range: Some(true),
            model_default_calibration: None,
            imu_quaternion: flagged.then_some([0.0, 0.1, 0.0, 0.995]),
            imu_bend_rad: flagged.then_some([0.1, -0.2]),
            setpoint_u_rad: f64::NAN,
            setpoint_v_rad: 0.0,
            pressures_pa: Some([2e5, 2.1e5, 1.9e5, 2e5]),
            pressures_ack_pa: (!flagged).then_some([2e5, 2.1e5, 1.9e5, 2e5]),
        }
    }

    #[test]
    fn encoded_samples_are_the_bytes_prost_writes_for_the_same_samples() {
        let rows: Vec<Row> = (1..=6).map(|i| row(i, i % 2 == 0)).collect();
        let mut enc = EncodedSamples::default();
        for r in &rows {
            enc.push_row(r);
        }
        assert_eq!(enc.len(), 6);
        let ours = ReadRunResponse::of_encoded(&mut enc);
        assert!(enc.is_empty(), "the batch is taken");
        let built = ReadRunResponse { samples: rows.iter().cloned().map(Row::into_sample).collect(), ..Default::default() };
        assert_eq!(ours.encode_to_vec(), built.encode_to_vec());
        assert_eq!(ours.encoded_len(), ours.encode_to_vec().len());
        // And a client reads them back as the samples (Debug, since NaN !=
        // NaN; the -0.0 comes back as 0.0, as proto3 has it either way).
        let back = ReadRunResponse::decode(&ours.encode_to_vec()[..]).expect("it parses");
        assert!(back.encoded.is_empty());
        assert_eq!(back.samples.len(), 6);
        assert_eq!(back.samples.capacity(), 6, "room for all six was made at the first");
        assert_eq!(format!("{:?}", &back.samples[1..]), format!("{:?}", &built.samples[1..]));
    }

    #[test]
    fn a_row_with_every_value_set_writes_every_field_runs_proto_declares() {
        use prost_types::FileDescriptorSet;
        let fds = FileDescriptorSet::decode(crate::v1::FILE_DESCRIPTOR_SET).expect("the build wrote it");
        let declared: std::collections::BTreeSet<u32> = fds
            .file
            .iter()
            .flat_map(|f| &f.message_type)
            .filter(|m| m.name() == "RunSample")
            .flat_map(|m| &m.field)
            .map(|f| f.number() as u32)
            .collect();
        let mut r = row(2, true);
        r.setpoint_v_rad = 0.3;
        r.valid = true;
        r.held = Some(true);
        r.model_default_calibration = Some(false);
        r.pressures_ack_pa = Some([1.0; 4]);
        let mut enc = EncodedSamples::default();
        enc.push_row(&r);
        let mut written = std::collections::BTreeSet::new();
        let mut buf = &enc.body[..];
        while !buf.is_empty() {
            let (tag, wire_type) = prost::encoding::decode_key(&mut buf).expect("a key");
            written.insert(tag);
            prost::encoding::skip_field(wire_type, tag, &mut buf, DecodeContext::default()).expect("a field");
        }
        assert_eq!(written, declared, "a RunSample field runs.proto declares is not encoded (or one it does not is)");
    }

    #[test]
    fn a_columnar_batch_and_unknown_fields_round_trip_as_prost_would() {
        let cols = RunColumns { rows: 2, sequence: vec![1, 2], ..Default::default() };
        let m = ReadRunResponse { columns: Some(cols.clone()), ..Default::default() };
        let mut bytes = m.encode_to_vec();
        // A field a later server might add (tag 9, varint 5) is skipped.
        bytes.extend_from_slice(&[9 << 3, 5]);
        let back = ReadRunResponse::decode(&bytes[..]).expect("it parses");
        assert_eq!(back.columns, Some(cols));
        assert!(ReadRunResponse::decode(&[0x0A, 0x05, 0x08][..]).is_err(), "a truncated sample is an error");
    }
}
