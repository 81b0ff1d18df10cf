//! The host's side of a link to an in-process [`MockBridge`] in virtual time:
//! every message goes through the real encoder, the bridge's byte decoder,
//! the firmware, and back through the host's decoder. No pty, no clock — for
//! deterministic tests of the driver and firmware, and for experiments that
//! run minutes of joint time in seconds.

use super::bridge::MockBridge;
use crate::error::DeviceError;
use crate::ldc1614::RegisterBus;
use crate::protocol::{BridgeMessage, FrameDecoder, HostMessage, encode_host};

/// A host talking to a mock bridge in virtual time.
pub struct VirtualLink {
    /// The bridge.
    pub bridge: MockBridge,
    /// Virtual host time, seconds.
    pub now_s: f64,
    decoder: FrameDecoder,
    tx_seq: u16,
    /// Messages received and not yet taken by a request.
    pub inbox: Vec<BridgeMessage>,
    /// Seconds a byte takes each way (10 bits at 921 600 baud ≈ 11 µs).
    pub byte_time_s: f64,
}

impl VirtualLink {
    /// A link to `bridge` at virtual time 0.
    pub fn new(bridge: MockBridge) -> Self {
        VirtualLink { bridge, now_s: 0.0, decoder: FrameDecoder::new(), tx_seq: 0, inbox: Vec::new(), byte_time_s: 10.0 / 921_600.0 }
    }

    /// Sends a message; returns its frame sequence number.
    pub fn send(&mut self, msg: &HostMessage) -> u16 {
        let seq = self.tx_seq;
        self.tx_seq = self.tx_seq.wrapping_add(1);
        let mut bytes = Vec::new();
        encode_host(msg, seq, &mut bytes);
        self.now_s += bytes.len() as f64 * self.byte_time_s;
        self.bridge.receive(&bytes, self.now_s);
        self.pump();
        seq
    }

    /// Sends raw bytes (garbage, half frames) to the bridge.
    pub fn send_raw(&mut self, bytes: &[u8]) {
        self.bridge.receive(bytes, self.now_s);
        self.pump();
    }

    fn pump(&mut self) {
        self.bridge.poll(self.now_s);
        let out = self.bridge.take_output();
        self.now_s += out.len() as f64 * self.byte_time_s;
        let mut msgs = Vec::new();
        self.decoder.push(&out, |r| {
            if let Ok(f) = r
                && let Ok(m) = BridgeMessage::parse(&f)
            {
                msgs.push(m);
            }
        });
        self.inbox.extend(msgs);
    }

    /// Advances virtual time by `dt_s`, letting the bridge run.
    pub fn run_for(&mut self, dt_s: f64) {
        let end = self.now_s + dt_s;
        while self.now_s < end {
            let next = self.bridge.next_deadline_s().clamp(self.now_s + 1e-5, end);
            self.now_s = next;
            self.pump();
        }
    }

    /// Takes every received message matching `pred`.
    pub fn take(&mut self, mut pred: impl FnMut(&BridgeMessage) -> bool) -> Vec<BridgeMessage> {
        let (hit, keep): (Vec<_>, Vec<_>) = self.inbox.drain(..).partition(|m| pred(m));
        self.inbox = keep;
        hit
    }

    /// Sends a command and returns the reply that answers it (Ack, Error, or the typed reply).
    pub fn request(&mut self, msg: &HostMessage, what: &'static str) -> Result<BridgeMessage, DeviceError> {
        let seq = self.send(msg);
        for _ in 0..100 {
            let found = self.inbox.iter().position(|m| m.answers(msg, seq));
            if let Some(i) = found {
                let reply = self.inbox.remove(i);
                if let BridgeMessage::Error { code, detail, .. } = reply {
                    return Err(DeviceError::Refused { command: what, code, detail });
                }
                return Ok(reply);
            }
            self.run_for(1e-4);
        }
        Err(DeviceError::Timeout(what))
    }
}

impl RegisterBus for VirtualLink {
    async fn write_register(&mut self, addr: u8, value: u16) -> Result<(), DeviceError> {
        self.request(&HostMessage::WriteRegister { addr, value }, "register write").map(|_| ())
    }

    async fn read_register(&mut self, addr: u8) -> Result<u16, DeviceError> {
        match self.request(&HostMessage::ReadRegister { addr }, "register read")? {
            BridgeMessage::RegisterValue { value, .. } => Ok(value),
            other => Err(DeviceError::InvalidArgument(format!("unexpected reply to a register read: {other:?}"))),
        }
    }

    async fn wait(&mut self, seconds: f64) {
        self.run_for(seconds);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ldc1614::{self, LdcConfig, convert};
    use crate::mock::bridge::{BridgeHardware, Faults};
    use crate::protocol::message::error_code;
    use bellows_model::sim::SimConfig;

    fn link(sim: &SimConfig) -> VirtualLink {
        VirtualLink::new(MockBridge::new(BridgeHardware::default(), sim).expect("valid sim"))
    }

    fn block_on<F: std::future::Future>(f: F) -> F::Output {
        tokio::runtime::Builder::new_current_thread().build().expect("runtime").block_on(f)
    }

    fn samples(link: &mut VirtualLink) -> Vec<crate::protocol::Sample> {
        link.take(|m| matches!(m, BridgeMessage::Sample(_)))
            .into_iter()
            .filter_map(|m| if let BridgeMessage::Sample(s) = m { Some(s) } else { None })
            .collect()
    }

    #[test]
    fn identify_configure_and_stream_without_gaps() {
        let mut l = link(&SimConfig::default());
        let id = l.request(&HostMessage::Identify, "identify").expect("answers");
        assert!(matches!(id, BridgeMessage::IdentifyReply { protocol_version: 2, channels: 4, .. }));
        let cfg = LdcConfig::default();
        let s = stream(&mut l, &cfg, 2.0);
        // ~490 sets/s (SETTLECOUNT 32) for 2 s, every one delivered, in order, each a whole set.
        assert!(s.len() > 960, "{}", s.len());
        for w in s.windows(2) {
            assert_eq!(w[1].sample_seq, w[0].sample_seq + 1);
            assert!(w[1].time_us > w[0].time_us);
        }
        assert!(s.iter().all(|x| x.flags == 0));
        let r = convert(&cfg, &[104e-12; 4], s[10].status, &s[10].data, false);
        assert!(r.iter().all(|c| c.inductance_h.is_some() && c.quality.is_ok()), "{r:?}");
        let c = l.bridge.counters();
        assert_eq!((c.overflows, c.mixed_passed, c.mixed_flagged, c.clean_flagged), (0, 0, 0, 0), "{c:?}");
    }

    fn stream(l: &mut VirtualLink, cfg: &LdcConfig, seconds: f64) -> Vec<crate::protocol::Sample> {
        block_on(ldc1614::configure(l, cfg)).expect("configures");
        let period_us = (cfg.set_period_s() * 1e6).round() as u32;
        let dwell_ns = (cfg.min_dwell_s() * 1e9).round() as u32;
        l.request(&HostMessage::StartStream { period_us, dwell_ns }, "start").expect("acked");
        let end = l.now_s + seconds;
        while l.now_s < end {
            l.run_for(0.1);
            l.request(&HostMessage::Heartbeat, "heartbeat").expect("acked");
        }
        samples(l)
    }

    /// The sample's time is the bridge clock at the data-ready edge (plus the
    /// interrupt's latency): against the chip's true set ends, exact to the µs.
    #[test]
    fn samples_are_stamped_at_the_data_ready_edge() {
        let mut l = link(&SimConfig::default());
        let s = stream(&mut l, &LdcConfig::default(), 0.5);
        let truth = l.bridge.take_truth();
        assert_eq!(truth.len(), s.len());
        let latency = BridgeHardware::default().isr_latency_s;
        for (x, t) in s.iter().zip(&truth) {
            assert_eq!(x.sample_seq, t.sample_seq);
            let err_us = f64::from(x.time_us) - (t.drdy_s + latency) * 1e6;
            assert!((-1.0..=0.0).contains(&err_us), "stamp {} µs, edge {} µs", x.time_us, t.drdy_s * 1e6);
            assert!(!t.mixed);
        }
    }

    /// A bridge that reads late gets mixed sets, and flags every one of them.
    #[test]
    fn a_slow_read_mixes_sets_and_flags_them_all() {
        let mut l = link(&SimConfig::default());
        let cfg = LdcConfig::default();
        // 1.5 dwells: channel 0 has always landed again before it is read.
        l.bridge.set_faults(Faults { slow_read_s: 1.5 * cfg.min_dwell_s(), ..Default::default() });
        let s = stream(&mut l, &cfg, 1.0);
        let c = l.bridge.counters();
        assert!(s.len() > 400);
        assert_eq!(c.mixed_passed, 0, "{c:?}");
        assert_eq!(c.mixed_flagged, s.len() as u64, "mixing is certain: {c:?}");
        assert!(s.iter().all(|x| x.flags & crate::protocol::message::sample_flags::LATE_READ != 0));
        assert!(c.overflows as usize >= s.len());
        let r = convert(&cfg, &[104e-12; 4], s[5].status, &s[5].data, s[5].flags != 0);
        assert!(r.iter().all(|c| c.quality.names().contains(&"set_uncertain") && !c.quality.rejects()), "{r:?}");
    }

    /// A read delayed past a whole set period: sets were lost behind one edge.
    #[test]
    fn a_read_later_than_a_set_counts_the_sets_it_lost() {
        let mut l = link(&SimConfig::default());
        let cfg = LdcConfig::default();
        l.bridge.set_faults(Faults { slow_read_s: 1.5 * cfg.set_period_s(), ..Default::default() });
        let s = stream(&mut l, &cfg, 1.0);
        assert!(s.iter().all(|x| x.flags & crate::protocol::message::sample_flags::MISSED_EDGE != 0));
        assert!(!l.take(|m| matches!(m, BridgeMessage::Error { code: error_code::OVERFLOW, .. })).is_empty());
        assert_eq!(l.bridge.counters().mixed_passed, 0);
    }

    /// A hot joint: the copper's resistance rises 0.39 %/K, R_P falls with
    /// it, and at 75 °C the default drive's 1.41 V falls to 1.18 V, under
    /// the 1.2 V of ERR_ALE, on every channel; at 25 °C none warns.
    #[test]
    fn a_hot_joint_lowers_every_tanks_amplitude_into_a_warning() {
        let cfg = LdcConfig::default();
        for (celsius, warns) in [(25.0, false), (75.0, true)] {
            let sim = SimConfig {
                thermal: bellows_model::sim::thermal::ThermalParams { start_c: celsius, ..Default::default() },
                ..Default::default()
            };
            let mut l = link(&sim);
            let s = stream(&mut l, &cfg, 0.2);
            let last = s.last().expect("samples");
            let r = convert(&cfg, &[104e-12; 4], last.status, &last.data, last.flags != 0);
            for (ch, c) in r.iter().enumerate() {
                assert_eq!(c.quality.names().contains(&"amplitude"), warns, "{celsius} °C ch{ch}: {:?}", c.quality.names());
                assert!(c.inductance_h.is_some() && !c.quality.rejects());
            }
        }
        let rp_75 = 60e3 / bellows_model::sim::thermal::copper_resistance_scale(75.0);
        let vp = crate::ldc1614::drive::amplitude_v(cfg.channels[0].idrive, rp_75);
        assert!(vp < 1.2 && vp > 1.1, "{vp} V");
    }

    /// An amplitude warning leaves the channel's value in use.
    #[test]
    fn an_amplitude_fault_warns_and_keeps_the_data() {
        let mut l = link(&SimConfig::default());
        let cfg = LdcConfig::default();
        l.bridge.set_faults(Faults { amplitude: Some(1), ..Default::default() });
        let s = stream(&mut l, &cfg, 0.2);
        let last = s.last().expect("samples");
        let r = convert(&cfg, &[104e-12; 4], last.status, &last.data, last.flags != 0);
        assert_eq!(r[1].quality.names(), vec!["amplitude"]);
        assert!(r[1].inductance_h.is_some() && !r[1].quality.rejects());
        assert!(r[0].quality.is_ok());
    }

    #[test]
    fn wrong_chip_id_is_refused_by_the_driver() {
        let mut l = link(&SimConfig::default());
        // A register the chip does not have is a NACK, reported with its address.
        let err = block_on(l.read_register(0x1D)).expect_err("0x1D does not exist");
        assert!(matches!(err, DeviceError::Refused { code: error_code::I2C, detail: 0x1D, .. }), "{err}");
        block_on(ldc1614::check_identity(&mut l)).expect("a real LDC1614");
    }

    #[test]
    fn drive_current_calibration_reads_init_idrive() {
        let mut l = link(&SimConfig::default());
        let cfg = LdcConfig::default();
        let tuned = block_on(ldc1614::calibrate_drive_current(&mut l, &cfg)).expect("calibrates");
        for ch in 0..4 {
            let vp = 4.0 * crate::mock::chip::idrive_current_a(tuned.channels[ch].idrive) * 60e3 / std::f64::consts::PI;
            assert!((1.2..=1.8).contains(&vp), "channel {ch}: IDRIVE {} gives {vp} V", tuned.channels[ch].idrive);
        }
    }

    #[test]
    fn output_watchdog_fires_on_silence_and_clears_on_a_command() {
        let mut l = link(&SimConfig::default());
        l.request(&HostMessage::ConfigureWatchdog { timeout_ms: 50, safe_counts: [100; 4] }, "watchdog").expect("acked");
        l.request(&HostMessage::SetOutputs { counts: [20_000; 4] }, "outputs").expect("acked");
        l.run_for(0.04);
        assert_eq!(l.bridge.outputs(), [20_000; 4]);
        l.run_for(0.02);
        assert!(l.bridge.watchdog_tripped());
        assert_eq!(l.bridge.outputs(), [100; 4]);
        assert!(!l.take(|m| matches!(m, BridgeMessage::Error { code: error_code::WATCHDOG, .. })).is_empty());
        l.request(&HostMessage::SetOutputs { counts: [30_000; 4] }, "outputs").expect("acked");
        assert!(!l.bridge.watchdog_tripped());
        assert!(l.request(&HostMessage::ConfigureWatchdog { timeout_ms: 5, safe_counts: [0; 4] }, "watchdog").is_err());
    }

    #[test]
    fn broken_coil_reaches_the_sample_quality() {
        let mut l = link(&SimConfig::default());
        let cfg = LdcConfig::default();
        block_on(ldc1614::configure(&mut l, &cfg)).expect("configures");
        l.bridge.set_faults(Faults { broken_coil: Some(2), over_range: Some(0), ..Default::default() });
        let s = stream(&mut l, &cfg, 0.05);
        let last = s.last().expect("samples");
        let r = convert(&cfg, &[104e-12; 4], last.status, &last.data, last.flags != 0);
        // A dead coil in autoscan: code 0 with an amplitude error (AN959 §3.3).
        assert!(r[2].inductance_h.is_none() && r[2].quality.names() == vec!["amplitude", "code_zero"], "{:?}", r[2]);
        assert!(r[0].inductance_h.is_none() && r[0].quality.names().contains(&"over_range"), "{:?}", r[0]);
        assert!(r[1].inductance_h.is_some() && r[3].inductance_h.is_some());
    }

    #[test]
    fn garbage_from_the_host_is_counted_not_fatal() {
        let mut l = link(&SimConfig::default());
        l.send_raw(&[0x42; 40]);
        l.send_raw(&[0x00, 0x13, 0x00]);
        let id = l.request(&HostMessage::Identify, "identify").expect("still answers");
        assert!(matches!(id, BridgeMessage::IdentifyReply { .. }));
        assert!(l.bridge.counters().rx_errors >= 1);
    }
}
