//! A run as an MCAP file that Foxglove and Lichtblick open: the live view's
//! channels and schemas ([`bellows_viz::Topic`]), rebuilt from the run log.
//!
//! What each topic holds (docs/foxglove.md says the same to readers):
//! - `/JOINT/raw`: one message per sample;
//! - `/JOINT/pose`: one per sample with an estimate, the pose StreamPose
//!   sends for a logged sample (epoch 0: the log keeps no stream epoch);
//! - `/JOINT/scene`, `/JOINT/tf`: samples with an estimate, thinned to
//!   `scene_hz` by [`bellows_viz::Decimator`] on their log times;
//! - `/JOINT/control`: one per sample recorded under control (a finite
//!   setpoint): setpoint, the inductance estimate, their difference and the
//!   commanded pressures. The log keeps no controller state, so ΔP, flags
//!   and timing are left unset;
//! - `/JOINT/imu`: one per sample with an IMU reading;
//! - `/JOINT/events`: the run's events as `foxglove.Log`.
//!
//! Times: `log_time` is the sample's acquired time, held from decreasing
//! (a reconnection can restart the host's stamps a little earlier);
//! `publish_time` is the acquired time as the host stamped it. Events sit
//! among the samples in time order. The run's metadata is an MCAP metadata
//! record named `bellows.run`. Chunks are LZ4-compressed ([`COMPRESSION`])
//! and the summary has a chunk index, so viewers can seek.
//!
//! The writer needs no seeking: it streams (ExportRun sends it in pieces).

use std::collections::{BTreeMap, VecDeque};
use std::io::Write;

use bellows_device::ldc1614::Quality;
use bellows_model::geometry::JointGeometry;
use bellows_model::kinematics::Bend;
use bellows_proto::v1 as pb;
use bellows_viz::{Decimator, JointLook, Topic};
use foxglove::messages::{Log, log};
use mcap::records::MessageHeader;
use mcap::write::NoSeek;
use prost::Message;

use crate::error::ServerError;
use crate::store::Run;
use crate::store::record::SampleRecord;

/// The scene's and tf's rate in an export unless asked otherwise, Hz: half
/// the live view's 60. A file is played back, not watched as it happens,
/// and the joint's fastest motion (time constants of a few hundred ms) is
/// smooth at 30 Hz; the scene is then a third of the file rather than half,
/// and the export twice as fast as at 60 (bellows-bench export). `--scene-hz
/// 60` gives the live rate.
pub const DEFAULT_SCENE_HZ: f64 = 30.0;

fn mcap_err(e: mcap::McapError) -> ServerError {
    ServerError::Io { context: "writing the MCAP file".into(), source: std::io::Error::other(e) }
}

/// How the run's joint looked, from its configuration snapshot: the
/// default geometry if the snapshot has none (runs recorded before it did).
pub fn look_of(run: &Run) -> JointLook {
    let snap: serde_json::Value = serde_json::from_str(&run.config_snapshot).unwrap_or_default();
    let geometry = serde_json::from_value::<JointGeometry>(snap["geometry"].clone()).unwrap_or_default();
    JointLook {
        joint: run.joint.clone(),
        geometry,
        arm_length_m: snap["arm_length_m"].as_f64().unwrap_or(0.0),
        payload_kg: snap["payload_kg"].as_f64().unwrap_or(0.0),
    }
}

/// Samples' messages, encoded: made by [`Messages`], written by
/// [`McapRun`], so that the two can run on two cores. One buffer holds a
/// whole batch's bytes (an allocation per batch, not per message).
#[derive(Debug, Default)]
pub struct Encoded {
    bytes: Vec<u8>,
    /// (topic, end of its bytes in `bytes`) of every message, in order.
    messages: Vec<(Topic, usize)>,
    /// Per sample: acquired time (ns since 1970, as the host stamped it),
    /// log time (held from decreasing), and the end of its messages in `messages`.
    samples: Vec<(u64, u64, usize)>,
}

impl Encoded {
    fn push<M: Message>(&mut self, topic: Topic, m: &M) {
        // Encoding into a Vec cannot fail: it grows as needed.
        let _ = m.encode(&mut self.bytes);
        self.messages.push((topic, self.bytes.len()));
    }
}

/// Turns a run's samples, in order, into their messages.
pub struct Messages {
    look: JointLook,
    decimate: Decimator,
    last_log_ns: u64,
    replay: crate::sample::ReplayContext,
    ticks: u64,
}

impl Messages {
    /// For `run`'s samples, with the scene and tf at `scene_hz`.
    pub fn new(run: &Run, scene_hz: f64) -> Self {
        let look = look_of(run);
        let shape = crate::sample::JointShape {
            h_m: look.geometry.cable_length_m,
            arm_length_m: (look.arm_length_m > 0.0).then_some(look.arm_length_m),
        };
        let replay =
            crate::sample::ReplayContext { epoch: 0, shape, fallback_calibration: run.calibrations().last().copied().unwrap_or(0) };
        Messages { look, decimate: Decimator::new(scene_hz), last_log_ns: 0, replay, ticks: 0 }
    }

    /// Adds the next sample's messages to `out`.
    pub fn sample(&mut self, rec: &SampleRecord, out: &mut Encoded) {
        let t = u64::try_from(rec.acquired_us).unwrap_or(0).saturating_mul(1000);
        let log_time = t.max(self.last_log_ns);
        self.last_log_ns = log_time;
        out.push(Topic::Raw, &raw_message(rec));
        let h_m = self.look.geometry.cable_length_m;
        let judged = crate::sample::JudgedSample::from_record(*rec, &self.replay);
        if let Some(p) = judged.pose() {
            out.push(Topic::Pose, &p);
            if self.decimate.pass(log_time)
                && let Some(snap) = judged.snapshot(log_time)
            {
                out.push(Topic::Scene, &bellows_viz::scene_update(&self.look, &snap));
                out.push(Topic::Tf, &bellows_viz::frame_transforms(&self.look, &snap));
            }
        }
        let pose = judged.pose.as_ref();
        if let Some(tick) = self.tick(rec, pose.map(|p| p.overall)) {
            out.push(Topic::Control, &tick);
        }
        let top = pose.map(|p| p.tip_position_m()).map_or([0.0, 0.0, h_m], |v| [v.x, v.y, v.z]);
        if let Some(imu) = bellows_viz::imu_pose(&self.look, t, top, rec.imu) {
            out.push(Topic::Imu, &imu);
        }
        out.samples.push((t, log_time, out.messages.len()));
    }

    /// The controller tick a controlled sample stands for.
    fn tick(&mut self, rec: &SampleRecord, estimate: Option<Bend>) -> Option<pb::ControllerTick> {
        let [su, sv] = rec.setpoint_rad;
        if !(su.is_finite() && sv.is_finite()) {
            return None;
        }
        self.ticks += 1;
        let (eu, ev) = estimate.map_or((f64::NAN, f64::NAN), |e| (e.u_rad, e.v_rad));
        Some(pb::ControllerTick {
            tick: self.ticks,
            time: Some(crate::convert::timestamp_from_us(rec.acquired_us)),
            sample_sequence: rec.sequence,
            setpoint: Some(pb::Setpoint { u_rad: su, v_rad: sv }),
            estimate: estimate.map(|_| pb::Setpoint { u_rad: eu, v_rad: ev }),
            error_u_rad: su - eu,
            error_v_rad: sv - ev,
            pressures_pa: if rec.pressures_pa.iter().all(|p| p.is_finite()) { rec.pressures_pa.to_vec() } else { Vec::new() },
            sample_to_command_us: f64::NAN,
            jitter_us: f64::NAN,
            ..Default::default()
        })
    }
}

/// A run being written as MCAP to `W`.
pub struct McapRun<W: Write> {
    w: mcap::Writer<NoSeek<W>>,
    joint: String,
    channels: BTreeMap<Topic, u16>,
    counts: BTreeMap<Topic, u64>,
    last_log_ns: u64,
    events: VecDeque<(u64, String, String)>,
    samples: u64,
}

impl<W: Write> McapRun<W> {
    /// Starts the file: header, schemas, channels, the run's metadata.
    /// `events` are (µs since 1970, kind, detail), in time order.
    pub fn new(out: W, run: &Run, events: Vec<(i64, String, String)>) -> Result<Self, ServerError> {
        let opts = mcap::WriteOptions::new()
            .compression(Some(COMPRESSION))
            .profile("")
            .library(format!("bellows {}", env!("CARGO_PKG_VERSION")))
            .disable_seeking(true);
        let mut w = opts.create(NoSeek::new(out)).map_err(mcap_err)?;
        let mut channels = BTreeMap::new();
        for t in Topic::ALL {
            let s = bellows_viz::schema(t);
            let schema = w.add_schema(&s.name, &s.encoding, &s.data).map_err(mcap_err)?;
            let id = w.add_channel(schema, &t.name(&run.joint), "protobuf", &BTreeMap::new()).map_err(mcap_err)?;
            channels.insert(t, id);
        }
        w.write_metadata(&mcap::records::Metadata { name: "bellows.run".into(), metadata: run_metadata(run) }).map_err(mcap_err)?;
        let ns = |us: i64| u64::try_from(us).unwrap_or(0).saturating_mul(1000);
        Ok(McapRun {
            w,
            joint: run.joint.clone(),
            channels,
            counts: BTreeMap::new(),
            last_log_ns: 0,
            events: events.into_iter().map(|(t, k, d)| (ns(t), k, d)).collect(),
            samples: 0,
        })
    }

    fn write(&mut self, topic: Topic, log_time: u64, publish_time: u64, data: &[u8]) -> Result<(), ServerError> {
        let n = self.counts.entry(topic).or_default();
        *n += 1;
        let header = MessageHeader {
            channel_id: self.channels[&topic],
            // Per channel, from 1 (MCAP's sequence is 32-bit; it wraps after 4 billion messages).
            sequence: *n as u32,
            log_time,
            publish_time,
        };
        self.w.write_to_known_channel(&header, data).map_err(mcap_err)
    }

    /// Writes the events due by `until_ns` (each at its time, held from decreasing).
    fn events_until(&mut self, until_ns: u64) -> Result<(), ServerError> {
        while self.events.front().is_some_and(|(t, _, _)| *t <= until_ns) {
            let Some((t, kind, detail)) = self.events.pop_front() else { break };
            let at = t.max(self.last_log_ns);
            self.last_log_ns = at;
            let msg = Log {
                timestamp: Some(bellows_viz::scene::timestamp(t)),
                level: if kind.contains("fault") || kind.contains("error") { log::Level::Warning } else { log::Level::Info } as i32,
                message: detail,
                name: kind,
                file: String::new(),
                line: 0,
            };
            self.write(Topic::Events, at, t, &msg.encode_to_vec())?;
        }
        Ok(())
    }

    /// Writes a batch of samples' messages, each after the events due by then.
    pub fn write_samples(&mut self, e: &Encoded) -> Result<(), ServerError> {
        let (mut message, mut byte) = (0, 0);
        for &(acquired, log, end) in &e.samples {
            self.samples += 1;
            self.events_until(acquired)?;
            let log = log.max(self.last_log_ns);
            self.last_log_ns = log;
            for &(topic, to) in &e.messages[message..end] {
                self.write(topic, log, acquired, &e.bytes[byte..to])?;
                byte = to;
            }
            message = end;
        }
        Ok(())
    }

    /// Writes the events after the last sample and the summary; returns the
    /// samples written, the messages written per topic, and the output.
    pub fn finish(mut self) -> Result<(u64, BTreeMap<String, u64>, W), ServerError> {
        self.events_until(u64::MAX)?;
        self.w.finish().map_err(mcap_err)?;
        let per_topic = self.counts.iter().map(|(t, n)| (t.name(&self.joint), *n)).collect();
        Ok((self.samples, per_topic, self.w.into_inner().into_inner()))
    }
}

/// The chunks' compression. LZ4, not zstd: it compresses several times
/// faster for files about twice as large, and the export is written on one
/// thread (docs/foxglove.md, "Two choices and why"). Both are MCAP's
/// standard codecs.
const COMPRESSION: mcap::Compression = mcap::Compression::Lz4;

/// The run's metadata as MCAP metadata: strings, named as in bellows.v1.Run.
fn run_metadata(run: &Run) -> BTreeMap<String, String> {
    let time = |us: i64| crate::convert::timestamp_from_us(us);
    let rfc = |t: prost_types::Timestamp| format!("{t}");
    let mut m = BTreeMap::new();
    m.insert("run_id".into(), run.run_id.to_string());
    m.insert("joint".into(), run.joint.clone());
    m.insert("label".into(), run.label.clone());
    m.insert("notes".into(), run.notes.clone());
    m.insert("started_by".into(), run.started_by.clone());
    m.insert("start_time".into(), rfc(time(run.started_at_us)));
    m.insert("end_time".into(), run.ended_at_us.map(|t| rfc(time(t))).unwrap_or_default());
    m.insert("state".into(), format!("{:?}", run.state).to_lowercase());
    m.insert("calibrations".into(), run.calibrations().iter().map(u32::to_string).collect::<Vec<_>>().join(","));
    m.insert("sample_count".into(), run.sample_count.to_string());
    m.insert("samples_lost".into(), run.samples_lost.to_string());
    m.insert("writer_lost".into(), run.writer_lost.to_string());
    m.insert("config_snapshot_json".into(), run.config_snapshot.clone());
    m.insert("bellows_version".into(), env!("CARGO_PKG_VERSION").into());
    m
}

/// A stored sample's raw channels, as StreamRaw sends them (epoch and bridge
/// sequence 0: the log keeps neither).
fn raw_message(rec: &SampleRecord) -> pb::StreamRawResponse {
    let finite = |v: f64| v.is_finite().then_some(v);
    pb::StreamRawResponse {
        sequence: rec.sequence,
        epoch: 0,
        bridge_sequence: 0,
        acquired_time: Some(crate::convert::timestamp_from_us(rec.acquired_us)),
        status: u32::from(rec.status),
        channels: (0..4)
            .map(|c| {
                let code = rec.raw[c] & 0x0FFF_FFFF;
                let q = Quality(rec.quality[c]);
                crate::convert::raw_channel(rec.raw[c], code, finite(rec.frequency_hz[c]), finite(rec.inductance_h[c]), q)
            })
            .collect(),
        missed: 0,
    }
}
