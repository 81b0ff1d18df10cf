//! Closed-loop control of one joint: the lease, the session loop, the
//! deadman and the safe state. The law itself is pure and lives in
//! [`bellows_model::control`]; this module runs it against the live joint.
//!
//! **Timing.** A session's loop is driven by a timer at the configured
//! period, not by sample arrival. The paper's controller ran at a fixed 15 ms
//! while the sensor converts at its own rate (about 590 sets/s with the
//! default LDC1614 configuration), the derivative's regression assumes evenly
//! spaced ticks, and the deadman must be checked even when samples stop. Each
//! tick takes the newest estimate, so its age is at most one sample period
//! plus the pipeline's latency; each session runs on a thread of its own,
//! apart from streaming, so a burst of pose subscribers cannot delay it.
//!
//! **Safety.** Every pressure the law produces is in [0, P_max]; the device
//! layer clamps again to the regulators' limit. A session ends in the safe
//! state (P_base with ΔP = 0, or hold) on finish, broken stream, deadman,
//! persistent sensor fault, disconnect or Stop. Faults shorter than
//! `fault_hold` make the controller hold its pressures without integrating.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use bellows_device::clock::SharedClock;
use bellows_model::control::ControllerConfig;
use bellows_model::kinematics::Bend;
use tokio::sync::watch;
use tokio_util::sync::CancellationToken;

use crate::error::ServerError;

/// How often the server's runtime stamps its beat.
const BEAT_PERIOD: Duration = Duration::from_millis(10);

/// The heartbeat of the server's own runtime, the one that reads every
/// client's messages off its connection. When a session's deadman fires,
/// the beat tells whose silence it was: a client that sent nothing, or a
/// server whose runtime did not run (starved by the OS, or blocked by work
/// that should have been elsewhere) and so read nothing.
#[derive(Clone)]
pub struct RuntimeBeat {
    inner: Arc<BeatInner>,
}

struct BeatInner {
    base: Instant,
    /// When the runtime last ran its beat, µs since `base`.
    last_us: AtomicU64,
    /// The latest gaps between beats longer than twice the period: (end, length), µs.
    stalls: Mutex<std::collections::VecDeque<(u64, u64)>>,
}

/// Stalls remembered: enough for any deadman window, at one stall per two beat periods.
const STALLS_KEPT: usize = 64;

impl RuntimeBeat {
    /// Starts the beat on the current runtime; it stops with `stop`.
    pub fn start(clock: SharedClock, stop: CancellationToken) -> Self {
        let beat = RuntimeBeat {
            inner: Arc::new(BeatInner {
                base: clock.now(),
                last_us: AtomicU64::new(0),
                stalls: Mutex::new(std::collections::VecDeque::with_capacity(STALLS_KEPT)),
            }),
        };
        let inner = Arc::clone(&beat.inner);
        tokio::spawn(async move {
            loop {
                let next = clock.now() + BEAT_PERIOD;
                tokio::select! {
                    () = stop.cancelled() => return,
                    () = clock.sleep_until(next) => inner.beat(clock.since(inner.base)),
                }
            }
        });
        beat
    }

    /// How long, within the last `window` before `now`, the runtime went
    /// without running: the longest of the gap still open now and the gaps
    /// that ended inside the window.
    pub fn stalled_within(&self, now: Instant, window: Duration) -> Duration {
        let i = &self.inner;
        let now_us = now.saturating_duration_since(i.base).as_micros() as u64;
        let open = now_us.saturating_sub(i.last_us.load(Ordering::Relaxed));
        let stalls = i.stalls.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
        let since = now_us.saturating_sub(window.as_micros() as u64);
        let recent = stalls.iter().filter(|(end, _)| *end >= since).map(|(_, len)| *len).max().unwrap_or(0);
        Duration::from_micros(open.max(recent))
    }
}

impl BeatInner {
    fn beat(&self, at: Duration) {
        let now = at.as_micros() as u64;
        let gap = now.saturating_sub(self.last_us.swap(now, Ordering::Relaxed));
        if gap > 2 * BEAT_PERIOD.as_micros() as u64 {
            let mut stalls = self.stalls.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
            if stalls.len() == STALLS_KEPT {
                stalls.pop_front();
            }
            stalls.push_back((now, gap));
        }
    }
}

/// The words of a deadman end: whose silence it was. The server is to blame
/// when its own runtime, which reads the client's messages, stood still for
/// at least half of the silence.
pub fn deadman_detail(silent: Duration, deadman: Duration, server_stall: Duration) -> String {
    let head = format!("no message for {} ms (deadman {} ms)", silent.as_millis(), deadman.as_millis());
    if server_stall * 2 >= silent {
        format!(
            "{head}: the server's own silence, not the client's: the runtime that reads the client's messages did not run for {} ms",
            server_stall.as_millis()
        )
    } else {
        format!("{head}: the client sent nothing")
    }
}

/// What a joint does when control ends or fails.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SafePolicy {
    /// Every bellows at P_base, ΔP = 0.
    Base,
    /// Keep the last commanded pressures (host side only).
    Hold,
}

/// A joint's controller configuration: the law plus the session's timing and safety.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ControlSettings {
    /// Gains, P_base, P_max, loop period, derivative window.
    pub law: ControllerConfig,
    /// Longest silence from the controlling client.
    pub deadman: Duration,
    /// Safe state.
    pub safe_state: SafePolicy,
    /// A sample older than this is stale.
    pub max_sample_age: Duration,
    /// How long a sensor fault is held through before going safe.
    pub fault_hold: Duration,
}

impl Default for ControlSettings {
    fn default() -> Self {
        ControlSettings {
            law: ControllerConfig::default(),
            deadman: Duration::from_millis(250),
            safe_state: SafePolicy::Base,
            max_sample_age: Duration::from_millis(50),
            fault_hold: Duration::from_millis(200),
        }
    }
}

impl ControlSettings {
    /// Checks everything against the joint's regulator limit `limit_pa`.
    pub fn validate(&self, limit_pa: f64) -> Result<(), ServerError> {
        self.law.validate().map_err(|e| ServerError::InvalidArgument(format!("controller: {e}")))?;
        if self.law.p_max_pa > limit_pa {
            return Err(ServerError::InvalidArgument(format!(
                "controller: P_max {} Pa is above the regulators' limit {} Pa",
                self.law.p_max_pa, limit_pa
            )));
        }
        let ms = |d: Duration| d.as_secs_f64() * 1e3;
        if !(10.0..=10_000.0).contains(&ms(self.deadman)) {
            return Err(ServerError::InvalidArgument(format!("controller: deadman {} ms must be 10 ms to 10 s", ms(self.deadman))));
        }
        if self.deadman.as_secs_f64() < 2.0 * self.law.period_s {
            return Err(ServerError::InvalidArgument(format!(
                "controller: deadman {} ms must be at least two loop periods ({} ms)",
                ms(self.deadman),
                2e3 * self.law.period_s
            )));
        }
        if !(1.0..=1000.0).contains(&ms(self.max_sample_age)) {
            return Err(ServerError::InvalidArgument(format!(
                "controller: max sample age {} ms must be 1 ms to 1 s",
                ms(self.max_sample_age)
            )));
        }
        if self.fault_hold > Duration::from_secs(5) {
            return Err(ServerError::InvalidArgument(format!("controller: fault hold {} ms must be at most 5 s", ms(self.fault_hold))));
        }
        Ok(())
    }

    /// The pressures of the safe state, given the last commanded ones.
    pub fn safe_pressures(&self, last: Option<[f64; 4]>) -> [f64; 4] {
        match (self.safe_state, last) {
            (SafePolicy::Hold, Some(p)) => p,
            _ => [self.law.p_base_pa; 4],
        }
    }
}

/// What the pipeline tells the controller about each sample.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Feedback {
    /// The sample's sequence number.
    pub sequence: u64,
    /// When its frame arrived from the bridge.
    pub received: Instant,
    /// The whole joint's (u, v) from the inductances, if this sample gave a valid one.
    pub estimate: Option<Bend>,
    /// The pose is valid (PoseQuality.valid): no channel rejected, the
    /// estimate succeeded and is one the joint can take.
    pub valid: bool,
    /// The inductances lay inside the calibrated range.
    pub in_range: bool,
    /// The IMU's orientation as one section, if a fresh reading exists.
    pub imu: Option<Bend>,
}

/// What the run log records per sample while the joint is controlled.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ControlRecord {
    /// Setpoint (u, v), radians.
    pub setpoint_rad: [f64; 2],
    /// Commanded P1…P4, pascals.
    pub pressures_pa: [f64; 4],
}

/// The holder of a joint's control lease.
#[derive(Debug, Clone)]
pub struct Lease {
    /// Who (the token's name).
    pub holder: String,
    /// Session number on this joint.
    pub session: u64,
    /// Ends the session.
    pub cancel: CancellationToken,
    /// Why it was cancelled, set before `cancel` fires.
    pub stopped_by: std::sync::Arc<Mutex<Option<String>>>,
}

/// The safe state as it is: what the bridge acknowledged, or why that is unknown.
#[derive(Debug, Clone, PartialEq)]
pub struct SafeOutcome {
    /// The acknowledged pressures (DAC codes converted back), pascals.
    pub acknowledged_pa: Option<[f64; 4]>,
    /// How that is known, or why it is not.
    pub detail: String,
}

/// A histogram of microsecond durations, 1 µs buckets up to 50 ms: exact
/// percentiles at that resolution without keeping every tick.
#[derive(Debug, Clone)]
pub struct MicrosHistogram {
    buckets: Vec<u64>,
    count: u64,
}

const HIST_MAX_US: usize = 50_000;

impl Default for MicrosHistogram {
    fn default() -> Self {
        MicrosHistogram { buckets: vec![0; HIST_MAX_US + 1], count: 0 }
    }
}

impl MicrosHistogram {
    /// Adds one duration.
    pub fn record(&mut self, d: Duration) {
        let us = (d.as_micros() as usize).min(HIST_MAX_US);
        self.buckets[us] += 1;
        self.count += 1;
    }

    /// The q-quantile (0…1), microseconds; 0 when empty.
    pub fn quantile_us(&self, q: f64) -> f64 {
        if self.count == 0 {
            return 0.0;
        }
        let target = ((q * self.count as f64).ceil() as u64).clamp(1, self.count);
        let mut seen = 0;
        for (us, n) in self.buckets.iter().enumerate() {
            seen += n;
            if seen >= target {
                return us as f64;
            }
        }
        HIST_MAX_US as f64
    }

    /// Durations recorded.
    pub fn count(&self) -> u64 {
        self.count
    }
}

/// Loop timing of a session.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct TimingSummary {
    /// Ticks run.
    pub ticks: u64,
    /// Ticks that started more than a period late.
    pub overruns: u64,
    /// Tick lateness p50, µs.
    pub jitter_p50_us: f64,
    /// Tick lateness p99, µs.
    pub jitter_p99_us: f64,
    /// Sample arrival → command written, p50, µs.
    pub sample_to_command_p50_us: f64,
    /// Sample arrival → command written, p99, µs.
    pub sample_to_command_p99_us: f64,
    /// Ticks a slow client did not receive.
    pub ticks_dropped: u64,
    /// Ticks whose command was not sent because the previous one was still unacknowledged.
    pub commands_coalesced: u64,
}

/// Ticks a tick subscriber may fall behind before it is told it missed some
/// (about 4 s at the paper's 15 ms).
const TICK_BUFFER: usize = 256;

/// A joint's control state, shared by the service, the session and the pipeline.
#[derive(Debug)]
pub struct JointControl {
    /// The configuration the next session uses.
    pub settings: Mutex<ControlSettings>,
    /// The session holding the joint, if any.
    pub lease: Mutex<Option<Lease>>,
    /// The last pressures commanded through this server.
    pub commanded: Mutex<Option<[f64; 4]>>,
    /// Setpoint and pressures of the running session, for the run log.
    pub record: watch::Sender<Option<ControlRecord>>,
    /// Timing of the running or last session.
    pub timing: Mutex<Option<TimingSummary>>,
    sessions: AtomicU64,
    /// Whether the lease is held, for waiting on its release without polling.
    held: watch::Sender<bool>,
    /// The joint's clock, which a wait for the lease runs out on.
    clock: SharedClock,
    /// Every controller tick, for the Foxglove live view (`/JOINT/control`):
    /// a broadcast, so a viewer that falls behind loses ticks and never holds
    /// up the controller.
    ticks: tokio::sync::broadcast::Sender<Arc<bellows_proto::v1::ControllerTick>>,
}

impl JointControl {
    /// Control state with `settings`.
    pub fn new(settings: ControlSettings, clock: SharedClock) -> Self {
        JointControl {
            clock,
            settings: Mutex::new(settings),
            lease: Mutex::new(None),
            commanded: Mutex::new(None),
            record: watch::channel(None).0,
            timing: Mutex::new(None),
            sessions: AtomicU64::new(0),
            held: watch::channel(false).0,
            ticks: tokio::sync::broadcast::channel(TICK_BUFFER).0,
        }
    }

    /// Ticks as the controller makes them.
    pub fn subscribe_ticks(&self) -> tokio::sync::broadcast::Receiver<Arc<bellows_proto::v1::ControllerTick>> {
        self.ticks.subscribe()
    }

    /// Shares a tick with the tick subscribers, if there are any (never waits).
    pub fn publish_tick(&self, tick: &bellows_proto::v1::ControllerTick) {
        if self.ticks.receiver_count() > 0 {
            let _ = self.ticks.send(Arc::new(tick.clone()));
        }
    }

    /// The configuration.
    pub fn settings(&self) -> ControlSettings {
        *self.settings.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Who holds the lease.
    pub fn holder(&self) -> Option<String> {
        self.lease.lock().unwrap_or_else(|p| p.into_inner()).as_ref().map(|l| l.holder.clone())
    }

    /// Takes the lease for `holder`, or says who has it.
    pub fn acquire(&self, joint: &str, holder: &str) -> Result<Lease, ServerError> {
        let mut slot = self.lease.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(l) = slot.as_ref() {
            return Err(ServerError::FailedPrecondition(format!(
                "joint {joint} is controlled by {} (session {}); Stop it or wait",
                l.holder, l.session
            )));
        }
        let lease = Lease {
            holder: holder.to_string(),
            session: self.sessions.fetch_add(1, Ordering::Relaxed) + 1,
            cancel: CancellationToken::new(),
            stopped_by: Default::default(),
        };
        *slot = Some(lease.clone());
        self.held.send_replace(true);
        Ok(lease)
    }

    /// Waits until no session holds the lease, for at most `limit`; whether it is free.
    pub async fn released(&self, limit: Duration) -> bool {
        let mut held = self.held.subscribe();
        self.clock.timeout(limit, held.wait_for(|h| !*h)).await.is_ok_and(|r| r.is_ok())
    }

    /// Releases the lease if `session` still holds it.
    pub fn release(&self, session: u64) {
        let mut slot = self.lease.lock().unwrap_or_else(|p| p.into_inner());
        if slot.as_ref().is_some_and(|l| l.session == session) {
            *slot = None;
            self.held.send_replace(false);
        }
    }

    /// Ends the running session, if any, saying who stopped it; true if there was one.
    pub fn stop_session(&self, by: &str) -> bool {
        let slot = self.lease.lock().unwrap_or_else(|p| p.into_inner());
        match slot.as_ref() {
            Some(l) => {
                *l.stopped_by.lock().unwrap_or_else(|p| p.into_inner()) = Some(by.to_string());
                l.cancel.cancel();
                true
            }
            None => false,
        }
    }

    /// Records what was last commanded.
    pub fn set_commanded(&self, p: [f64; 4]) {
        *self.commanded.lock().unwrap_or_else(|p| p.into_inner()) = Some(p);
    }

    /// The last commanded pressures.
    pub fn commanded(&self) -> Option<[f64; 4]> {
        *self.commanded.lock().unwrap_or_else(|p| p.into_inner())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_deadman_end_names_whose_silence_it_was() {
        let ms = Duration::from_millis;
        let client = deadman_detail(ms(260), ms(250), ms(12));
        assert!(client.starts_with("no message for 260 ms (deadman 250 ms)") && client.contains("the client sent nothing"), "{client}");
        let server = deadman_detail(ms(260), ms(250), ms(240));
        assert!(server.contains("the server's own silence") && server.contains("240 ms"), "{server}");
    }

    /// On the mock clock: a move of 120 ms in one step is a runtime that did
    /// not run for 120 ms, whatever the machine was doing meanwhile.
    #[tokio::test]
    async fn the_beat_sees_its_runtime_blocked() {
        let clock = bellows_device::clock::MockClock::new();
        let c: SharedClock = Arc::new(clock.clone());
        let beat = RuntimeBeat::start(Arc::clone(&c), CancellationToken::new());
        let step = |d: Duration| {
            let clock = clock.clone();
            async move {
                // The beat's next wait is registered before the clock moves past it.
                while clock.next_deadline().is_none() {
                    tokio::task::yield_now().await;
                }
                clock.advance(d);
                tokio::task::yield_now().await;
            }
        };
        for _ in 0..3 {
            step(BEAT_PERIOD).await;
        }
        assert!(beat.stalled_within(c.now(), Duration::from_secs(1)) < BEAT_PERIOD * 2, "a beat every period is no stall");
        step(Duration::from_millis(120)).await;
        assert!(beat.stalled_within(c.now(), Duration::from_secs(1)) >= Duration::from_millis(120));
        // Once it runs again, the gap is remembered inside a window that covers it, and not outside.
        for _ in 0..3 {
            step(BEAT_PERIOD).await;
        }
        assert!(beat.stalled_within(c.now(), Duration::from_secs(30)) >= Duration::from_millis(120));
        for _ in 0..20 {
            step(BEAT_PERIOD).await;
        }
        assert!(beat.stalled_within(c.now(), Duration::from_millis(100)) < Duration::from_millis(120));
    }

    #[test]
    fn lease_is_exclusive_and_names_its_holder() {
        let c = JointControl::new(ControlSettings::default(), bellows_device::clock::real());
        let a = c.acquire("joint0", "alice").expect("free");
        let err = c.acquire("joint0", "bob").unwrap_err().to_string();
        assert!(err.contains("alice") && err.contains("session 1"), "{err}");
        c.release(a.session + 7);
        assert!(c.acquire("joint0", "bob").is_err(), "a stale release must not free another session's lease");
        assert!(c.stop_session("carol"));
        assert!(a.cancel.is_cancelled());
        c.release(a.session);
        assert!(c.acquire("joint0", "bob").is_ok());
    }

    /// On the mock clock: the wait runs out exactly at its limit, or ends
    /// when the lease is released, whatever the machine is doing.
    #[tokio::test]
    async fn waiting_for_the_lease_ends_when_it_is_released_or_at_the_limit() {
        let clock = bellows_device::clock::MockClock::new();
        let c = Arc::new(JointControl::new(ControlSettings::default(), Arc::new(clock.clone())));
        assert!(c.released(Duration::from_secs(1)).await, "free from the start");
        let a = c.acquire("joint0", "alice").expect("free");
        let wait = |limit: Duration| {
            let c = Arc::clone(&c);
            tokio::spawn(async move { c.released(limit).await })
        };
        let step = Duration::from_millis(1);
        let held = wait(Duration::from_millis(100));
        clock.run_for(Duration::from_millis(99), step).await;
        assert!(!held.is_finished(), "the wait ran out early");
        clock.run_for(step, step).await;
        assert!(!held.await.expect("joins"), "held: the wait runs out at 100 ms");
        let released = wait(Duration::from_secs(5));
        clock.run_for(Duration::from_millis(30), step).await;
        c.release(a.session);
        assert!(released.await.expect("joins"), "released after 30 ms");
        assert_eq!(clock.elapsed(), Duration::from_millis(130));
    }

    #[test]
    fn settings_are_validated() {
        let ok = ControlSettings::default();
        assert!(ok.validate(0.41e6).is_ok());
        let e = |s: ControlSettings| s.validate(0.41e6).unwrap_err().to_string();
        assert!(e(ControlSettings { law: ControllerConfig { p_max_pa: 0.5e6, ..ok.law }, ..ok }).contains("regulators' limit"));
        assert!(e(ControlSettings { deadman: Duration::from_millis(20), ..ok }).contains("two loop periods"));
        assert!(e(ControlSettings { law: ControllerConfig { k_p_per_s: f64::NAN, ..ok.law }, ..ok }).contains("k_p"));
        assert!(e(ControlSettings { law: ControllerConfig { period_s: 0.0001, ..ok.law }, ..ok }).contains("loop period"));
        assert_eq!(ok.safe_pressures(Some([1.0; 4])), [0.2e6; 4]);
        let hold = ControlSettings { safe_state: SafePolicy::Hold, ..ok };
        assert_eq!(hold.safe_pressures(Some([1.0; 4])), [1.0; 4]);
        assert_eq!(hold.safe_pressures(None), [0.2e6; 4]);
    }

    #[test]
    fn histogram_quantiles() {
        let mut h = MicrosHistogram::default();
        for us in 1..=100u64 {
            h.record(Duration::from_micros(us));
        }
        assert_eq!(h.quantile_us(0.5), 50.0);
        assert_eq!(h.quantile_us(0.99), 99.0);
        h.record(Duration::from_secs(3));
        assert_eq!(h.quantile_us(1.0), HIST_MAX_US as f64);
    }
}
