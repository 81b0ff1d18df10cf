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

/// One stored sample's values, before they are laid out as a
/// [`v1::RunSample`] (a row read) or into a [`v1::RunColumns`] batch (a
/// columnar read): the server computes a sample once, into this, and both
/// layouts come from it. `None` where RunSample leaves a list empty.
// Each field is RunSample's of the same name, documented in runs.proto.
#[allow(missing_docs)]
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Row {
    pub sequence: u64,
    pub acquired_time_us: i64,
    pub t_s: f64,
    pub status: u32,
    /// `None` under omit_raw.
    pub raw: Option<[u32; CHANNELS]>,
    pub quality: Option<[u32; CHANNELS]>,
    pub frequency_hz: [f64; CHANNELS],
    pub inductance_h: [f64; CHANNELS],
    pub channel_flags: [String; CHANNELS],
    pub distal_u_rad: f64,
    pub distal_v_rad: f64,
    pub proximal_u_rad: f64,
    pub proximal_v_rad: f64,
    pub overall_u_rad: f64,
    pub overall_v_rad: f64,
    pub tip_position_m: Option<[f64; 3]>,
    pub lateral_displacement_x_m: f64,
    pub lateral_displacement_y_m: f64,
    pub calibration: u32,
    pub valid: bool,
    pub invalid_reasons: Vec<String>,
    pub held: Option<bool>,
    pub outside_calibrated_range: Option<bool>,
    pub model_default_calibration: Option<bool>,
    pub imu_quaternion: Option<[f64; 4]>,
    pub imu_bend_rad: Option<[f64; 2]>,
    pub setpoint_u_rad: f64,
    pub setpoint_v_rad: f64,
    pub pressures_pa: Option<[f64; 4]>,
    pub pressures_ack_pa: Option<[f64; 4]>,
}

fn opt_vec<T: Copy, const N: usize>(v: Option<[T; N]>) -> Vec<T> {
    v.map(|a| a.to_vec()).unwrap_or_default()
}

/// The first `N` values of `v`, NaN-padded.
fn pad<const N: usize>(v: &[f64]) -> [f64; N] {
    std::array::from_fn(|i| v.get(i).copied().unwrap_or(f64::NAN))
}

fn exact<T: Copy, const N: usize>(v: &[T]) -> Option<[T; N]> {
    v.try_into().ok()
}

impl Row {
    /// The sample as a row read sends it.
    pub fn into_sample(self) -> v1::RunSample {
        v1::RunSample {
            sequence: self.sequence,
            acquired_time_us: self.acquired_time_us,
            inductance_h: self.inductance_h.to_vec(),
            distal_u_rad: self.distal_u_rad,
            distal_v_rad: self.distal_v_rad,
            proximal_u_rad: self.proximal_u_rad,
            proximal_v_rad: self.proximal_v_rad,
            raw: opt_vec(self.raw),
            quality: opt_vec(self.quality),
            status: self.status,
            setpoint_u_rad: self.setpoint_u_rad,
            setpoint_v_rad: self.setpoint_v_rad,
            pressures_pa: opt_vec(self.pressures_pa),
            imu_quaternion: opt_vec(self.imu_quaternion),
            t_s: self.t_s,
            frequency_hz: self.frequency_hz.to_vec(),
            overall_u_rad: self.overall_u_rad,
            overall_v_rad: self.overall_v_rad,
            tip_position_m: opt_vec(self.tip_position_m),
            lateral_displacement_x_m: self.lateral_displacement_x_m,
            lateral_displacement_y_m: self.lateral_displacement_y_m,
            calibration: self.calibration,
            imu_bend_rad: opt_vec(self.imu_bend_rad),
            pressures_ack_pa: opt_vec(self.pressures_ack_pa),
            channel_flags: self.channel_flags.into(),
            valid: self.valid,
            invalid_reasons: self.invalid_reasons,
            held: self.held,
            outside_calibrated_range: self.outside_calibrated_range,
            model_default_calibration: self.model_default_calibration,
        }
    }

    /// The values of a row read's sample (the inverse of [`Row::into_sample`]).
    pub fn of_sample(s: &v1::RunSample) -> Row {
        Row {
            sequence: s.sequence,
            acquired_time_us: s.acquired_time_us,
            t_s: s.t_s,
            status: s.status,
            raw: exact(&s.raw),
            quality: exact(&s.quality),
            frequency_hz: pad(&s.frequency_hz),
            inductance_h: pad(&s.inductance_h),
            channel_flags: std::array::from_fn(|c| s.channel_flags.get(c).cloned().unwrap_or_default()),
            distal_u_rad: s.distal_u_rad,
            distal_v_rad: s.distal_v_rad,
            proximal_u_rad: s.proximal_u_rad,
            proximal_v_rad: s.proximal_v_rad,
            overall_u_rad: s.overall_u_rad,
            overall_v_rad: s.overall_v_rad,
            tip_position_m: exact(&s.tip_position_m),
            lateral_displacement_x_m: s.lateral_displacement_x_m,
            lateral_displacement_y_m: s.lateral_displacement_y_m,
            calibration: s.calibration,
            valid: s.valid,
            invalid_reasons: s.invalid_reasons.clone(),
            held: s.held,
            outside_calibrated_range: s.outside_calibrated_range,
            model_default_calibration: s.model_default_calibration,
            imu_quaternion: exact(&s.imu_quaternion),
            imu_bend_rad: exact(&s.imu_bend_rad),
            setpoint_u_rad: s.setpoint_u_rad,
            setpoint_v_rad: s.setpoint_v_rad,
            pressures_pa: exact(&s.pressures_pa),
            pressures_ack_pa: exact(&s.pressures_ack_pa),
        }
    }
}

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

/// A list of `n` values, or empty when they are all NaN (RunSample's "no value").
fn list(v: &[f64]) -> Vec<f64> {
    if v.iter().all(|x| x.is_nan()) { vec![] } else { v.to_vec() }
}

impl ColumnsBuilder {
    /// An empty batch.
    pub fn new() -> Self {
        let mut b = Self::default();
        b.cols.strings.push(String::new());
        b
    }

    fn text(&mut self, s: &str) -> u32 {
        // Most samples are clean: no flags, no reasons.
        if s.is_empty() {
            return 0;
        }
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

    /// Adds one sample of a row read.
    pub fn push(&mut self, s: &v1::RunSample) {
        self.push_row(&Row::of_sample(s));
    }

    /// Adds one sample.
    pub fn push_row(&mut self, r: &Row) {
        let flags = [0, 1, 2, 3].map(|c| self.text(&r.channel_flags[c]));
        let reasons = if r.invalid_reasons.is_empty() { 0 } else { self.text(&r.invalid_reasons.join("|")) };
        let nan4 = [f64::NAN; 4];
        let c = &mut self.cols;
        c.rows += 1;
        c.sequence.push(r.sequence);
        c.acquired_time_us.push(r.acquired_time_us);
        c.t_s.push(r.t_s);
        c.status.push(r.status);
        // Under omit_raw every sample's raw and quality are absent, and so are the columns.
        c.raw.extend_from_slice(r.raw.as_ref().map_or(&[][..], |v| &v[..]));
        c.quality.extend_from_slice(r.quality.as_ref().map_or(&[][..], |v| &v[..]));
        c.frequency_hz.extend_from_slice(&r.frequency_hz);
        c.inductance_h.extend_from_slice(&r.inductance_h);
        c.channel_flags.extend_from_slice(&flags);
        c.distal_u_rad.push(r.distal_u_rad);
        c.distal_v_rad.push(r.distal_v_rad);
        c.proximal_u_rad.push(r.proximal_u_rad);
        c.proximal_v_rad.push(r.proximal_v_rad);
        c.overall_u_rad.push(r.overall_u_rad);
        c.overall_v_rad.push(r.overall_v_rad);
        c.tip_position_m.extend_from_slice(&r.tip_position_m.unwrap_or([f64::NAN; 3]));
        c.lateral_displacement_x_m.push(r.lateral_displacement_x_m);
        c.lateral_displacement_y_m.push(r.lateral_displacement_y_m);
        c.calibration.push(r.calibration);
        c.valid.push(r.valid);
        c.invalid_reasons.push(reasons);
        c.held.push(tri(r.held));
        c.outside_calibrated_range.push(tri(r.outside_calibrated_range));
        c.model_default_calibration.push(tri(r.model_default_calibration));
        c.imu_quaternion.extend_from_slice(&r.imu_quaternion.unwrap_or(nan4));
        c.imu_bend_rad.extend_from_slice(&r.imu_bend_rad.unwrap_or([f64::NAN; 2]));
        c.setpoint_u_rad.push(r.setpoint_u_rad);
        c.setpoint_v_rad.push(r.setpoint_v_rad);
        c.pressures_pa.extend_from_slice(&r.pressures_pa.unwrap_or(nan4));
        c.pressures_ack_pa.extend_from_slice(&r.pressures_ack_pa.unwrap_or(nan4));
    }

    /// The batch, leaving this builder empty for the next.
    pub fn take(&mut self) -> v1::RunColumns {
        let cols = std::mem::take(&mut self.cols);
        self.index.clear();
        self.cols.strings.push(String::new());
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
#[allow(clippy::too_many_lines, reason = "one column after another, each checked for its length; the list is the RunColumns message")]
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
