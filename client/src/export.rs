//! Run exports: CSV, JSON lines and Parquet, with the same columns in each.
//!
//! Every value comes from the server's [`pb::RunSample`] (the server computes
//! the whole-joint bend, the tip and the flags), so that every client reads
//! the same numbers. A value that does not exist is an empty CSV cell, a JSON
//! `null` or a Parquet null; never 0. Column names carry their units; the
//! list, with what each means, is in docs/runs.md (a test keeps the two equal).

use std::io::Write;
use std::sync::Arc;

use arrow_array::builder::{
    BooleanBuilder, Float64Builder, StringBuilder, TimestampMicrosecondBuilder, UInt16Builder, UInt32Builder, UInt64Builder,
};
use arrow_array::{ArrayRef, RecordBatch};
use arrow_schema::{DataType, Field, Schema, TimeUnit};
use bellows_proto::v1 as pb;

use crate::ClientError;

/// The file formats.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    /// Comma-separated values with a header row.
    Csv,
    /// One JSON object per line.
    Jsonl,
    /// Apache Parquet, snappy-compressed, typed columns.
    Parquet,
}

/// A column's type.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    /// An unsigned integer.
    U64,
    /// A 32-bit unsigned integer.
    U32,
    /// A 16-bit mask.
    U16,
    /// Microseconds since 1970, UTC (RFC 3339 in text formats).
    Time,
    /// A float; NaN is absent.
    F64,
    /// Text; empty is absent for optional columns.
    Str,
    /// A truth value, possibly unknown.
    Bool,
}

/// One cell.
#[derive(Debug, Clone, PartialEq)]
pub enum Value {
    /// An unsigned integer.
    U64(u64),
    /// A 32-bit unsigned integer.
    U32(u32),
    /// A 16-bit mask.
    U16(u16),
    /// Microseconds since 1970.
    Time(i64),
    /// A float (NaN: absent).
    F64(f64),
    /// Text (`None`: absent).
    Str(Option<String>),
    /// A truth value (`None`: unknown).
    Bool(Option<bool>),
}

type Getter = Box<dyn Fn(&pb::RunSample) -> Value + Send + Sync>;

/// A column: its name (with its unit), type and how to read it.
pub struct Column {
    /// The name, e.g. `u_distal_rad`.
    pub name: String,
    /// Its type.
    pub kind: Kind,
    get: Getter,
}

impl std::fmt::Debug for Column {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Column").field("name", &self.name).field("kind", &self.kind).finish()
    }
}

fn col(name: impl Into<String>, kind: Kind, get: impl Fn(&pb::RunSample) -> Value + Send + Sync + 'static) -> Column {
    Column { name: name.into(), kind, get: Box::new(get) }
}

fn at(v: &[f64], i: usize) -> Value {
    Value::F64(v.get(i).copied().unwrap_or(f64::NAN))
}

/// Every column, in file order.
pub fn columns() -> Vec<Column> {
    let mut c = vec![
        col("sequence", Kind::U64, |s| Value::U64(s.sequence)),
        col("time", Kind::Time, |s| Value::Time(s.acquired_time_us)),
        col("t_s", Kind::F64, |s| Value::F64(s.t_s)),
        col("status", Kind::U16, |s| Value::U16(u16::try_from(s.status).unwrap_or(u16::MAX))),
    ];
    for ch in 0..4 {
        c.push(col(format!("ch{ch}_raw"), Kind::U32, move |s| Value::U32(s.raw.get(ch).copied().unwrap_or(0))));
        c.push(col(format!("ch{ch}_frequency_hz"), Kind::F64, move |s| at(&s.frequency_hz, ch)));
        c.push(col(format!("ch{ch}_inductance_h"), Kind::F64, move |s| at(&s.inductance_h, ch)));
        c.push(col(format!("ch{ch}_quality"), Kind::U16, move |s| Value::U16(s.quality.get(ch).map_or(0, |&q| q as u16))));
        c.push(col(format!("ch{ch}_flags"), Kind::Str, move |s| Value::Str(s.channel_flags.get(ch).cloned())));
    }
    c.extend([
        col("u_proximal_rad", Kind::F64, |s| Value::F64(s.proximal_u_rad)),
        col("v_proximal_rad", Kind::F64, |s| Value::F64(s.proximal_v_rad)),
        col("u_distal_rad", Kind::F64, |s| Value::F64(s.distal_u_rad)),
        col("v_distal_rad", Kind::F64, |s| Value::F64(s.distal_v_rad)),
        col("u_overall_rad", Kind::F64, |s| Value::F64(s.overall_u_rad)),
        col("v_overall_rad", Kind::F64, |s| Value::F64(s.overall_v_rad)),
        col("tip_x_m", Kind::F64, |s| at(&s.tip_position_m, 0)),
        col("tip_y_m", Kind::F64, |s| at(&s.tip_position_m, 1)),
        col("tip_z_m", Kind::F64, |s| at(&s.tip_position_m, 2)),
        col("lateral_x_m", Kind::F64, |s| Value::F64(s.lateral_displacement_x_m)),
        col("lateral_y_m", Kind::F64, |s| Value::F64(s.lateral_displacement_y_m)),
        col("calibration_version", Kind::U32, |s| Value::U32(s.calibration)),
        col("valid", Kind::Bool, |s| Value::Bool(Some(s.valid))),
        col("held", Kind::Bool, |s| Value::Bool(s.held)),
        col("outside_calibrated_range", Kind::Bool, |s| Value::Bool(s.outside_calibrated_range)),
        col("invalid_reasons", Kind::Str, |s| Value::Str(Some(s.invalid_reasons.join("|")).filter(|v| !v.is_empty()))),
        col("imu_qx", Kind::F64, |s| at(&s.imu_quaternion, 0)),
        col("imu_qy", Kind::F64, |s| at(&s.imu_quaternion, 1)),
        col("imu_qz", Kind::F64, |s| at(&s.imu_quaternion, 2)),
        col("imu_qw", Kind::F64, |s| at(&s.imu_quaternion, 3)),
        col("u_imu_rad", Kind::F64, |s| at(&s.imu_bend_rad, 0)),
        col("v_imu_rad", Kind::F64, |s| at(&s.imu_bend_rad, 1)),
        col("u_setpoint_rad", Kind::F64, |s| Value::F64(s.setpoint_u_rad)),
        col("v_setpoint_rad", Kind::F64, |s| Value::F64(s.setpoint_v_rad)),
    ]);
    for p in 0..4 {
        c.push(col(format!("p{}_cmd_pa", p + 1), Kind::F64, move |s| at(&s.pressures_pa, p)));
    }
    for p in 0..4 {
        c.push(col(format!("p{}_ack_pa", p + 1), Kind::F64, move |s| at(&s.pressures_ack_pa, p)));
    }
    c
}

/// RFC 3339 of microseconds since 1970, in UTC.
pub fn rfc3339(us: i64) -> String {
    prost_types::Timestamp { seconds: us.div_euclid(1_000_000), nanos: (us.rem_euclid(1_000_000) * 1000) as i32 }.to_string()
}

/// Writes samples in one format; call [`Exporter::finish`] at the end.
pub struct Exporter<W: Write + Send> {
    columns: Vec<Column>,
    out: Out<W>,
    rows: u64,
    line: String,
}

enum Out<W: Write + Send> {
    Csv(W),
    Jsonl(W),
    Parquet { writer: Box<parquet::arrow::ArrowWriter<W>>, schema: Arc<Schema>, builders: Vec<Builder>, pending: usize },
}

enum Builder {
    U64(UInt64Builder),
    U32(UInt32Builder),
    U16(UInt16Builder),
    Time(TimestampMicrosecondBuilder),
    F64(Float64Builder),
    Str(StringBuilder),
    Bool(BooleanBuilder),
}

/// Rows per Parquet row group written at once: bounded memory whatever the run's length.
const PARQUET_BATCH: usize = 65_536;

fn builder(kind: Kind) -> Builder {
    match kind {
        Kind::U64 => Builder::U64(UInt64Builder::with_capacity(PARQUET_BATCH)),
        Kind::U32 => Builder::U32(UInt32Builder::with_capacity(PARQUET_BATCH)),
        Kind::U16 => Builder::U16(UInt16Builder::with_capacity(PARQUET_BATCH)),
        Kind::Time => Builder::Time(TimestampMicrosecondBuilder::with_capacity(PARQUET_BATCH).with_timezone("UTC")),
        Kind::F64 => Builder::F64(Float64Builder::with_capacity(PARQUET_BATCH)),
        Kind::Str => Builder::Str(StringBuilder::new()),
        Kind::Bool => Builder::Bool(BooleanBuilder::with_capacity(PARQUET_BATCH)),
    }
}

fn data_type(kind: Kind) -> DataType {
    match kind {
        Kind::U64 => DataType::UInt64,
        Kind::U32 => DataType::UInt32,
        Kind::U16 => DataType::UInt16,
        Kind::Time => DataType::Timestamp(TimeUnit::Microsecond, Some("UTC".into())),
        Kind::F64 => DataType::Float64,
        Kind::Str => DataType::Utf8,
        Kind::Bool => DataType::Boolean,
    }
}

fn io_err(e: impl std::fmt::Display) -> ClientError {
    ClientError::Local(format!("writing the export: {e}"))
}

impl<W: Write + Send> Exporter<W> {
    /// An exporter writing `format` to `out` (a CSV gets its header now).
    pub fn new(format: Format, mut out: W) -> Result<Self, ClientError> {
        let columns = columns();
        let out = match format {
            Format::Csv => {
                let header: Vec<&str> = columns.iter().map(|c| c.name.as_str()).collect();
                writeln!(out, "{}", header.join(",")).map_err(io_err)?;
                Out::Csv(out)
            }
            Format::Jsonl => Out::Jsonl(out),
            Format::Parquet => {
                let fields: Vec<Field> = columns.iter().map(|c| Field::new(&c.name, data_type(c.kind), c.kind != Kind::U64)).collect();
                let schema = Arc::new(Schema::new(fields));
                let props = parquet::file::properties::WriterProperties::builder()
                    .set_compression(parquet::basic::Compression::SNAPPY)
                    .set_created_by(format!("bellows {}", env!("CARGO_PKG_VERSION")))
                    .build();
                let writer = parquet::arrow::ArrowWriter::try_new(out, Arc::clone(&schema), Some(props)).map_err(io_err)?;
                let builders = columns.iter().map(|c| builder(c.kind)).collect();
                Out::Parquet { writer: Box::new(writer), schema, builders, pending: 0 }
            }
        };
        Ok(Exporter { columns, out, rows: 0, line: String::with_capacity(1024) })
    }

    /// Writes one sample.
    pub fn push(&mut self, s: &pb::RunSample) -> Result<(), ClientError> {
        use std::fmt::Write as _;
        self.rows += 1;
        match &mut self.out {
            Out::Csv(w) => {
                self.line.clear();
                for (i, c) in self.columns.iter().enumerate() {
                    if i > 0 {
                        self.line.push(',');
                    }
                    // Writing into a String cannot fail.
                    let _ = match (c.get)(s) {
                        Value::U64(v) => write!(self.line, "{v}"),
                        Value::U32(v) => write!(self.line, "{v}"),
                        Value::U16(v) => write!(self.line, "{v}"),
                        Value::Time(us) => write!(self.line, "{}", rfc3339(us)),
                        Value::F64(v) if v.is_finite() => write!(self.line, "{v}"),
                        Value::F64(_) | Value::Str(None) | Value::Bool(None) => Ok(()),
                        // Flags and reasons hold no commas or quotes; quote anyway if one ever does.
                        Value::Str(Some(t)) if t.contains([',', '"', '\n']) => write!(self.line, "\"{}\"", t.replace('"', "\"\"")),
                        Value::Str(Some(t)) => write!(self.line, "{t}"),
                        Value::Bool(Some(b)) => write!(self.line, "{b}"),
                    };
                }
                self.line.push('\n');
                w.write_all(self.line.as_bytes()).map_err(io_err)
            }
            Out::Jsonl(w) => {
                // Keys in the documented column order (a map would sort them).
                let mut line = Vec::with_capacity(64 * self.columns.len());
                line.push(b'{');
                for (i, c) in self.columns.iter().enumerate() {
                    if i > 0 {
                        line.push(b',');
                    }
                    let v = match (c.get)(s) {
                        Value::U64(v) => v.into(),
                        Value::U32(v) => v.into(),
                        Value::U16(v) => v.into(),
                        Value::Time(us) => rfc3339(us).into(),
                        Value::F64(v) => serde_json::Number::from_f64(v).map_or(serde_json::Value::Null, serde_json::Value::Number),
                        Value::Str(t) => t.map_or(serde_json::Value::Null, serde_json::Value::String),
                        Value::Bool(b) => b.map_or(serde_json::Value::Null, serde_json::Value::Bool),
                    };
                    serde_json::to_writer(&mut line, &c.name).map_err(io_err)?;
                    line.push(b':');
                    serde_json::to_writer(&mut line, &v).map_err(io_err)?;
                }
                line.extend_from_slice(b"}\n");
                w.write_all(&line).map_err(io_err)
            }
            Out::Parquet { writer, schema, builders, pending } => {
                for (c, b) in self.columns.iter().zip(builders.iter_mut()) {
                    match (b, (c.get)(s)) {
                        (Builder::U64(b), Value::U64(v)) => b.append_value(v),
                        (Builder::U32(b), Value::U32(v)) => b.append_value(v),
                        (Builder::U16(b), Value::U16(v)) => b.append_value(v),
                        (Builder::Time(b), Value::Time(v)) => b.append_value(v),
                        (Builder::F64(b), Value::F64(v)) => b.append_option(v.is_finite().then_some(v)),
                        (Builder::Str(b), Value::Str(v)) => b.append_option(v),
                        (Builder::Bool(b), Value::Bool(v)) => b.append_option(v),
                        // Every column's getter returns its own kind (columns() pairs them).
                        _ => return Err(io_err(format!("column {} returned a value of another type", c.name))),
                    }
                }
                *pending += 1;
                if *pending >= PARQUET_BATCH {
                    flush_batch(writer, schema, builders)?;
                    *pending = 0;
                }
                Ok(())
            }
        }
    }

    /// Flushes and closes the file; returns the rows written.
    pub fn finish(self) -> Result<u64, ClientError> {
        match self.out {
            Out::Csv(mut w) | Out::Jsonl(mut w) => w.flush().map_err(io_err)?,
            Out::Parquet { mut writer, schema, mut builders, pending } => {
                if pending > 0 {
                    flush_batch(&mut writer, &schema, &mut builders)?;
                }
                writer.close().map_err(io_err)?;
            }
        }
        Ok(self.rows)
    }
}

fn flush_batch<W: Write + Send>(
    writer: &mut parquet::arrow::ArrowWriter<W>,
    schema: &Arc<Schema>,
    builders: &mut [Builder],
) -> Result<(), ClientError> {
    let arrays: Vec<ArrayRef> = builders
        .iter_mut()
        .map(|b| -> ArrayRef {
            match b {
                Builder::U64(b) => Arc::new(b.finish()),
                Builder::U32(b) => Arc::new(b.finish()),
                Builder::U16(b) => Arc::new(b.finish()),
                Builder::Time(b) => Arc::new(b.finish()),
                Builder::F64(b) => Arc::new(b.finish()),
                Builder::Str(b) => Arc::new(b.finish()),
                Builder::Bool(b) => Arc::new(b.finish()),
            }
        })
        .collect();
    let batch = RecordBatch::try_new(Arc::clone(schema), arrays).map_err(io_err)?;
    writer.write(&batch).map_err(io_err)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(seq: u64) -> pb::RunSample {
        pb::RunSample {
            sequence: seq,
            acquired_time_us: 1_797_000_000_000_000 + seq as i64 * 2000,
            t_s: seq as f64 * 0.002,
            inductance_h: vec![1.24e-5, f64::NAN, 1.2e-5, 1.23e-5],
            frequency_hz: vec![4.42e6, f64::NAN, 4.5e6, 4.44e6],
            raw: vec![1, 2, 3, 4],
            quality: vec![0, 0x40, 0, 0],
            channel_flags: vec![String::new(), "code_zero".into(), String::new(), String::new()],
            distal_u_rad: 0.1,
            distal_v_rad: -0.1,
            proximal_u_rad: 0.2,
            proximal_v_rad: f64::NAN,
            overall_u_rad: 0.3,
            overall_v_rad: 0.0,
            tip_position_m: vec![0.01, 0.02, 0.19],
            calibration: 3,
            valid: false,
            invalid_reasons: vec!["channel 1 rejected: code_zero".into()],
            held: Some(true),
            setpoint_u_rad: f64::NAN,
            setpoint_v_rad: f64::NAN,
            pressures_pa: vec![2e5; 4],
            ..Default::default()
        }
    }

    #[test]
    fn column_names_are_unique_and_carry_units() {
        let c = columns();
        let mut names: Vec<&str> = c.iter().map(|c| c.name.as_str()).collect();
        names.sort_unstable();
        let n = names.len();
        names.dedup();
        assert_eq!(names.len(), n, "duplicate column names");
        for c in &c {
            let unitless =
                ["sequence", "time", "status", "calibration_version", "valid", "held", "outside_calibrated_range", "invalid_reasons"];
            let ok = unitless.contains(&c.name.as_str())
                || ["_raw", "_quality", "_flags", "_rad", "_m", "_pa", "_hz", "_h", "_s"].iter().any(|u| c.name.ends_with(u))
                || c.name.starts_with("imu_q");
            assert!(ok, "{} names no unit", c.name);
        }
    }

    #[test]
    fn csv_leaves_absent_values_empty_never_zero() {
        let mut e = Exporter::new(Format::Csv, Vec::new()).expect("csv");
        e.push(&sample(1)).expect("row");
        let Out::Csv(bytes) = e.out else { unreachable!("a CSV exporter") };
        let text = String::from_utf8(bytes).expect("utf-8");
        let mut lines = text.lines();
        let header: Vec<&str> = lines.next().expect("header").split(',').collect();
        let row: Vec<&str> = lines.next().expect("row").split(',').collect();
        assert_eq!(header.len(), row.len());
        let cell = |name: &str| row[header.iter().position(|h| *h == name).expect(name)];
        assert_eq!(cell("ch1_inductance_h"), "");
        assert_eq!(cell("v_proximal_rad"), "");
        assert_eq!(cell("u_setpoint_rad"), "");
        assert_eq!(cell("p1_ack_pa"), "");
        assert_eq!(cell("u_imu_rad"), "");
        assert_eq!(cell("outside_calibrated_range"), "");
        assert_eq!(cell("p1_cmd_pa"), "200000");
        assert_eq!(cell("ch1_flags"), "code_zero");
        assert_eq!(cell("held"), "true");
        assert_eq!(cell("time"), "2026-12-11T14:40:00.002Z");
    }

    #[test]
    fn jsonl_uses_null_for_absent_values() {
        let mut e = Exporter::new(Format::Jsonl, Vec::new()).expect("jsonl");
        e.push(&sample(1)).expect("row");
        let Out::Jsonl(bytes) = e.out else { unreachable!("a JSON-lines exporter") };
        let v: serde_json::Value = serde_json::from_slice(&bytes).expect("one JSON object");
        assert_eq!(v["ch1_frequency_hz"], serde_json::Value::Null);
        assert_eq!(v["ch0_frequency_hz"], 4.42e6);
        assert_eq!(v["calibration_version"], 3);
        assert_eq!(v["valid"], false);
        // The keys come in the columns' order, as CSV's header has them.
        let text = String::from_utf8(bytes.clone()).expect("utf-8");
        let keys: Vec<String> = e.columns.iter().map(|c| c.name.clone()).collect();
        let at: Vec<usize> = keys.iter().map(|k| text.find(&format!("\"{k}\":")).expect("every column a key")).collect();
        assert!(at.windows(2).all(|w| w[0] < w[1]), "keys out of the columns' order: {text}");
    }

    #[test]
    fn parquet_writes_every_row_in_batches_with_typed_nullable_columns() {
        let path = std::env::temp_dir().join(format!("bellows-export-{}.parquet", std::process::id()));
        let file = std::fs::File::create(&path).expect("temp file");
        let mut e = Exporter::new(Format::Parquet, file).expect("parquet");
        let n = PARQUET_BATCH as u64 + 10;
        for s in 0..n {
            e.push(&sample(s)).expect("row");
        }
        assert_eq!(e.finish().expect("closes"), n);
        let reader = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(std::fs::File::open(&path).expect("reopen"))
            .expect("a Parquet file");
        let schema = reader.schema().clone();
        assert_eq!(
            schema.field_with_name("time").expect("time").data_type(),
            &DataType::Timestamp(TimeUnit::Microsecond, Some("UTC".into()))
        );
        assert_eq!(schema.field_with_name("ch0_quality").expect("mask").data_type(), &DataType::UInt16);
        let mut rows = 0;
        let mut nulls = 0;
        for b in reader.build().expect("reader") {
            let b = b.expect("batch");
            rows += b.num_rows();
            nulls += b.column_by_name("ch1_inductance_h").expect("column").null_count();
        }
        assert_eq!((rows as u64, nulls as u64), (n, n), "every row, and the rejected channel null in each");
        let _ = std::fs::remove_file(&path);
    }
}

#[cfg(test)]
mod docs {
    /// docs/runs.md lists every column: a column added here and not there (or
    /// the reverse) fails.
    #[test]
    fn docs_list_every_column_in_order() {
        let doc = include_str!("../../docs/runs.md");
        let mut listed = Vec::new();
        for line in doc.lines().filter(|l| l.starts_with("| `")) {
            let cell = line.split('|').nth(1).unwrap_or_default();
            let names: Vec<&str> = cell.split('`').skip(1).step_by(2).collect();
            // "a … b" rows name a per-channel or per-regulator family by its ends.
            if cell.contains('…') && names.len() == 2 {
                let (first, last) = (names[0], names[1]);
                let digit = |s: &str| s.chars().find(|c| c.is_ascii_digit()).and_then(|c| c.to_digit(10)).unwrap_or(0);
                let (a, b) = (digit(first), digit(last));
                for k in a..=b {
                    listed.push(first.replacen(&a.to_string(), &k.to_string(), 1));
                }
            } else {
                listed.extend(names.iter().map(|s| s.to_string()));
            }
        }
        let mut cols: Vec<String> = super::columns().into_iter().map(|c| c.name).collect();
        // The doc groups each channel's columns by kind, so the two are compared as sets.
        listed.sort();
        cols.sort();
        assert_eq!(listed, cols);
    }
}
