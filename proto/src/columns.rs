//! The columnar layout of a run's samples ([`v1::RunColumns`]), both ways.
//!
//! It lives beside the generated code because it is part of the API: the
//! server lays a batch of [`v1::RunSample`]s out as arrays, and a client that
//! wants rows back (the CLI's exports) turns them into the same samples. A
//! round trip is the identity (tested below), so a columnar read can never
//! say anything a row read does not.

use std::collections::HashMap;

use crate::v1;

/// Values per sample of the per-channel fields.
const CHANNELS: usize = 4;

/// Lays samples out as [`v1::RunColumns`], one batch at a time.
#[derive(Debug, Default)]
pub struct ColumnsBuilder {
    cols: v1::RunColumns,
    index: HashMap<String, u32>,
}

fn tri(b: Option<bool>) -> i32 {
    match b {
        None => -1,
        Some(false) => 0,
        Some(true) => 1,
    }
}

fn untri(x: i32) -> Option<bool> {
    match x {
        0 => Some(false),
        1 => Some(true),
        _ => None,
    }
}

/// `n` values from `v`, NaN-padded: RunSample leaves a list empty where no
/// value exists, and a column needs a cell anyway.
fn fixed(out: &mut Vec<f64>, v: &[f64], n: usize) {
    out.extend((0..n).map(|i| v.get(i).copied().unwrap_or(f64::NAN)));
}

/// A list of `n` values, or empty when they are all NaN (RunSample's "no value").
fn list(v: &[f64]) -> Vec<f64> {
    if v.iter().all(|x| x.is_nan()) { vec![] } else { v.to_vec() }
}

impl ColumnsBuilder {
    /// An empty batch.
    pub fn new() -> Self {
        let mut b = Self::default();
        b.text("");
        b
    }

    fn text(&mut self, s: &str) -> u32 {
        if let Some(&i) = self.index.get(s) {
            return i;
        }
        // A batch holds a few thousand samples, so its distinct texts number far below u32::MAX.
        let i = self.cols.strings.len() as u32;
        self.cols.strings.push(s.to_owned());
        self.index.insert(s.to_owned(), i);
        i
    }

    /// Samples in the batch so far.
    pub fn rows(&self) -> usize {
        self.cols.rows as usize
    }

    /// Adds one sample.
    pub fn push(&mut self, s: &v1::RunSample) {
        let flags: Vec<u32> = (0..CHANNELS).map(|c| self.text(s.channel_flags.get(c).map_or("", String::as_str))).collect();
        let reasons = self.text(&s.invalid_reasons.join("|"));
        let c = &mut self.cols;
        c.rows += 1;
        c.sequence.push(s.sequence);
        c.acquired_time_us.push(s.acquired_time_us);
        c.t_s.push(s.t_s);
        c.status.push(s.status);
        // Under omit_raw every sample's raw and quality are empty, and so are the columns.
        c.raw.extend_from_slice(&s.raw);
        c.quality.extend_from_slice(&s.quality);
        fixed(&mut c.frequency_hz, &s.frequency_hz, CHANNELS);
        fixed(&mut c.inductance_h, &s.inductance_h, CHANNELS);
        c.channel_flags.extend(flags);
        c.distal_u_rad.push(s.distal_u_rad);
        c.distal_v_rad.push(s.distal_v_rad);
        c.proximal_u_rad.push(s.proximal_u_rad);
        c.proximal_v_rad.push(s.proximal_v_rad);
        c.overall_u_rad.push(s.overall_u_rad);
        c.overall_v_rad.push(s.overall_v_rad);
        fixed(&mut c.tip_position_m, &s.tip_position_m, 3);
        c.lateral_displacement_x_m.push(s.lateral_displacement_x_m);
        c.lateral_displacement_y_m.push(s.lateral_displacement_y_m);
        c.calibration.push(s.calibration);
        c.valid.push(s.valid);
        c.invalid_reasons.push(reasons);
        c.held.push(tri(s.held));
        c.outside_calibrated_range.push(tri(s.outside_calibrated_range));
        c.model_default_calibration.push(tri(s.model_default_calibration));
        fixed(&mut c.imu_quaternion, &s.imu_quaternion, 4);
        fixed(&mut c.imu_bend_rad, &s.imu_bend_rad, 2);
        c.setpoint_u_rad.push(s.setpoint_u_rad);
        c.setpoint_v_rad.push(s.setpoint_v_rad);
        fixed(&mut c.pressures_pa, &s.pressures_pa, 4);
        fixed(&mut c.pressures_ack_pa, &s.pressures_ack_pa, 4);
    }

    /// The batch, leaving this builder empty for the next.
    pub fn take(&mut self) -> v1::RunColumns {
        let cols = std::mem::take(&mut self.cols);
        self.index.clear();
        self.text("");
        cols
    }
}

/// Why a [`v1::RunColumns`] cannot be read.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ColumnsError(pub String);

impl std::fmt::Display for ColumnsError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "malformed RunColumns: {}", self.0)
    }
}

impl std::error::Error for ColumnsError {}

/// The samples of a batch, as a row read would have sent them. A batch
/// whose arrays do not have the lengths `rows` implies is refused.
pub fn rows(c: &v1::RunColumns) -> Result<Vec<v1::RunSample>, ColumnsError> {
    let n = c.rows as usize;
    let check = |name: &str, len: usize, per: usize, may_be_empty: bool| {
        if len == n * per || (may_be_empty && len == 0) {
            Ok(())
        } else {
            Err(ColumnsError(format!("{name} has {len} values for {n} rows")))
        }
    };
    check("sequence", c.sequence.len(), 1, false)?;
    check("acquired_time_us", c.acquired_time_us.len(), 1, false)?;
    check("t_s", c.t_s.len(), 1, false)?;
    check("status", c.status.len(), 1, false)?;
    check("raw", c.raw.len(), CHANNELS, true)?;
    check("quality", c.quality.len(), CHANNELS, true)?;
    for (name, len) in [
        ("frequency_hz", c.frequency_hz.len()),
        ("inductance_h", c.inductance_h.len()),
        ("channel_flags", c.channel_flags.len()),
        ("imu_quaternion", c.imu_quaternion.len()),
        ("pressures_pa", c.pressures_pa.len()),
        ("pressures_ack_pa", c.pressures_ack_pa.len()),
    ] {
        check(name, len, CHANNELS, false)?;
    }
    for (name, len) in [
        ("distal_u_rad", c.distal_u_rad.len()),
        ("distal_v_rad", c.distal_v_rad.len()),
        ("proximal_u_rad", c.proximal_u_rad.len()),
        ("proximal_v_rad", c.proximal_v_rad.len()),
        ("overall_u_rad", c.overall_u_rad.len()),
        ("overall_v_rad", c.overall_v_rad.len()),
        ("lateral_displacement_x_m", c.lateral_displacement_x_m.len()),
        ("lateral_displacement_y_m", c.lateral_displacement_y_m.len()),
        ("calibration", c.calibration.len()),
        ("valid", c.valid.len()),
        ("invalid_reasons", c.invalid_reasons.len()),
        ("held", c.held.len()),
        ("outside_calibrated_range", c.outside_calibrated_range.len()),
        ("model_default_calibration", c.model_default_calibration.len()),
        ("setpoint_u_rad", c.setpoint_u_rad.len()),
        ("setpoint_v_rad", c.setpoint_v_rad.len()),
    ] {
        check(name, len, 1, false)?;
    }
    check("tip_position_m", c.tip_position_m.len(), 3, false)?;
    check("imu_bend_rad", c.imu_bend_rad.len(), 2, false)?;
    let text = |i: u32| c.strings.get(i as usize).ok_or_else(|| ColumnsError(format!("text index {i} beyond {} texts", c.strings.len())));
    let four = |v: &[f64], i: usize| list(&v[i * CHANNELS..(i + 1) * CHANNELS]);
    let has_raw = !c.raw.is_empty();
    (0..n)
        .map(|i| {
            let reasons = text(c.invalid_reasons[i])?;
            Ok(v1::RunSample {
                sequence: c.sequence[i],
                acquired_time_us: c.acquired_time_us[i],
                inductance_h: c.inductance_h[i * CHANNELS..(i + 1) * CHANNELS].to_vec(),
                distal_u_rad: c.distal_u_rad[i],
                distal_v_rad: c.distal_v_rad[i],
                proximal_u_rad: c.proximal_u_rad[i],
                proximal_v_rad: c.proximal_v_rad[i],
                raw: if has_raw { c.raw[i * CHANNELS..(i + 1) * CHANNELS].to_vec() } else { vec![] },
                quality: if c.quality.is_empty() { vec![] } else { c.quality[i * CHANNELS..(i + 1) * CHANNELS].to_vec() },
                status: c.status[i],
                setpoint_u_rad: c.setpoint_u_rad[i],
                setpoint_v_rad: c.setpoint_v_rad[i],
                pressures_pa: four(&c.pressures_pa, i),
                imu_quaternion: four(&c.imu_quaternion, i),
                t_s: c.t_s[i],
                frequency_hz: c.frequency_hz[i * CHANNELS..(i + 1) * CHANNELS].to_vec(),
                overall_u_rad: c.overall_u_rad[i],
                overall_v_rad: c.overall_v_rad[i],
                tip_position_m: list(&c.tip_position_m[i * 3..(i + 1) * 3]),
                lateral_displacement_x_m: c.lateral_displacement_x_m[i],
                lateral_displacement_y_m: c.lateral_displacement_y_m[i],
                calibration: c.calibration[i],
                imu_bend_rad: list(&c.imu_bend_rad[i * 2..(i + 1) * 2]),
                pressures_ack_pa: four(&c.pressures_ack_pa, i),
                channel_flags: (0..CHANNELS).map(|ch| text(c.channel_flags[i * CHANNELS + ch]).cloned()).collect::<Result<_, _>>()?,
                valid: c.valid[i],
                invalid_reasons: if reasons.is_empty() { vec![] } else { reasons.split('|').map(str::to_owned).collect() },
                held: untri(c.held[i]),
                outside_calibrated_range: untri(c.outside_calibrated_range[i]),
                model_default_calibration: untri(c.model_default_calibration[i]),
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(seq: u64, imu: bool) -> v1::RunSample {
        v1::RunSample {
            sequence: seq,
            acquired_time_us: 1_800_000_000_000_000 + seq as i64 * 1000,
            inductance_h: vec![1.24e-5, f64::NAN, 1.20e-5, 1.23e-5],
            distal_u_rad: -0.24,
            distal_v_rad: 0.17,
            proximal_u_rad: 0.15,
            proximal_v_rad: -0.07,
            raw: vec![1, 2, 3, 4],
            quality: vec![0, 0x40, 0, 0],
            status: 0x4F,
            setpoint_u_rad: f64::NAN,
            setpoint_v_rad: f64::NAN,
            pressures_pa: if imu { vec![2e5, 2.1e5, 1.9e5, 2e5] } else { vec![] },
            imu_quaternion: if imu { vec![0.0, 0.1, 0.0, 0.995] } else { vec![] },
            t_s: seq as f64 * 1e-3,
            frequency_hz: vec![4.4e6, f64::NAN, 4.5e6, 4.4e6],
            overall_u_rad: 0.1,
            overall_v_rad: 0.2,
            tip_position_m: if imu { vec![0.01, 0.02, 0.19] } else { vec![] },
            lateral_displacement_x_m: 0.01,
            lateral_displacement_y_m: 0.02,
            calibration: 3,
            imu_bend_rad: if imu { vec![0.1, -0.2] } else { vec![] },
            pressures_ack_pa: vec![],
            channel_flags: vec!["".into(), "code_zero".into(), "".into(), "amplitude|stale".into()],
            valid: !imu,
            invalid_reasons: if imu { vec!["channel 1 rejected: code_zero".into(), "x".into()] } else { vec![] },
            held: if imu { Some(true) } else { None },
            outside_calibrated_range: Some(false),
            model_default_calibration: None,
        }
    }

    /// NaN never equals itself, so samples are compared by their encoding.
    fn same(a: &[v1::RunSample], b: &[v1::RunSample]) {
        use prost::Message;
        assert_eq!(a.len(), b.len());
        for (x, y) in a.iter().zip(b) {
            assert_eq!(x.encode_to_vec(), y.encode_to_vec(), "{x:?}\n{y:?}");
        }
    }

    #[test]
    fn a_batch_reads_back_as_the_samples_it_was_made_of() {
        let samples: Vec<_> = (0..7).map(|i| sample(i, i % 2 == 0)).collect();
        let mut b = ColumnsBuilder::new();
        samples.iter().for_each(|s| b.push(s));
        let cols = b.take();
        assert_eq!(cols.rows, 7);
        assert_eq!(cols.inductance_h.len(), 28);
        assert_eq!(cols.tip_position_m.len(), 21);
        // Texts are sent once: "", code_zero, amplitude|stale and the two reason lists.
        assert_eq!(cols.strings[0], "");
        assert_eq!(cols.strings.len(), 4);
        same(&rows(&cols).expect("well formed"), &samples);
        // The builder starts again empty.
        assert_eq!(b.rows(), 0);
        b.push(&samples[1]);
        same(&rows(&b.take()).expect("well formed"), &samples[1..2]);
    }

    #[test]
    fn omit_raw_leaves_raw_and_quality_empty_both_ways() {
        let mut s = sample(1, false);
        s.raw.clear();
        s.quality.clear();
        let mut b = ColumnsBuilder::new();
        b.push(&s);
        b.push(&s);
        let cols = b.take();
        assert!(cols.raw.is_empty() && cols.quality.is_empty());
        same(&rows(&cols).expect("well formed"), &[s.clone(), s]);
    }

    #[test]
    fn a_batch_with_short_arrays_or_a_bad_index_is_refused() {
        let mut b = ColumnsBuilder::new();
        b.push(&sample(1, true));
        let good = b.take();
        let mut short = good.clone();
        short.t_s.clear();
        assert_eq!(rows(&short).unwrap_err().0, "t_s has 0 values for 1 rows");
        let mut bad = good.clone();
        bad.channel_flags[2] = 99;
        assert!(rows(&bad).unwrap_err().0.contains("text index 99"));
        let mut odd = good;
        odd.raw.pop();
        assert!(rows(&odd).is_err());
    }
}
