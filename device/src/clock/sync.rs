//! Mapping the bridge's microsecond clock onto the host's monotonic clock.
//!
//! Samples carry the bridge's 32-bit µs timestamp of their STATUS read, not
//! the host's time: a sample's arrival is late by a variable transport delay
//! (USB frames, scheduler), and the bridge's crystal runs fast or slow by tens
//! of ppm. As Klipper does for its MCUs, the host fits
//! host_arrival ≈ a + b·bridge_time by exponentially weighted least squares
//! (time constant [`ClockSync::WINDOW`] samples), which tracks offset and
//! drift, and then shifts the line down to the lower envelope of the
//! residuals: the samples that arrived fastest define zero transport delay.
//! The envelope is the minimum residual over the last
//! [`ClockSync::FLOOR_WINDOW_S`] of bridge time (a monotonic deque), so a
//! burst of late samples is ignored while a lasting change of the delay floor
//! is followed within that window. A sample's acquisition time is the mapped
//! bridge time.

/// Bridge clock → host clock estimator.
#[derive(Debug, Clone)]
pub struct ClockSync {
    last_raw: Option<u32>,
    wraps: u64,
    origin_us: Option<u64>,
    n: f64,
    mean_x: f64,
    mean_y: f64,
    sxx: f64,
    sxy: f64,
    /// (x, residual) candidates for the sliding minimum, residuals increasing.
    floor_window: std::collections::VecDeque<(f64, f64)>,
}

impl Default for ClockSync {
    fn default() -> Self {
        Self::new()
    }
}

impl ClockSync {
    /// Effective number of recent samples the fit weighs.
    pub const WINDOW: f64 = 2000.0;
    /// Span of bridge time over which the fastest arrival defines the floor, seconds.
    pub const FLOOR_WINDOW_S: f64 = 1.0;

    /// An estimator with no samples.
    pub fn new() -> Self {
        ClockSync {
            last_raw: None,
            wraps: 0,
            origin_us: None,
            n: 0.0,
            mean_x: 0.0,
            mean_y: 0.0,
            sxx: 0.0,
            sxy: 0.0,
            floor_window: std::collections::VecDeque::with_capacity(1024),
        }
    }

    /// Extends a wrapping 32-bit µs timestamp to 64 bits (the clock wraps every 71.6 min).
    pub fn unwrap(&mut self, raw: u32) -> u64 {
        if let Some(last) = self.last_raw
            && raw < last
            && last - raw > 0x8000_0000
        {
            self.wraps += 1;
        }
        self.last_raw = Some(raw);
        (self.wraps << 32) | u64::from(raw)
    }

    /// Bridge seconds since the first sample for an unwrapped timestamp.
    fn x(&mut self, us: u64) -> f64 {
        let origin = *self.origin_us.get_or_insert(us);
        us.wrapping_sub(origin) as f64 * 1e-6
    }

    /// Adds a sample that arrived at host time `arrival_s` (seconds on any
    /// monotonic scale) stamped `raw_us` by the bridge; returns its mapped
    /// acquisition time on the host scale.
    pub fn observe(&mut self, raw_us: u32, arrival_s: f64) -> f64 {
        let us = self.unwrap(raw_us);
        let x = self.x(us);
        let y = arrival_s;
        self.n += 1.0;
        let w = 1.0 / self.n.min(Self::WINDOW);
        // Exponentially weighted means and covariances (West's update).
        let dx = x - self.mean_x;
        let dy = y - self.mean_y;
        self.mean_x += w * dx;
        self.mean_y += w * dy;
        self.sxx = (1.0 - w) * (self.sxx + w * dx * dx);
        self.sxy = (1.0 - w) * (self.sxy + w * dx * dy);
        let residual = y - self.line(x);
        while self.floor_window.back().is_some_and(|&(_, r)| r >= residual) {
            self.floor_window.pop_back();
        }
        self.floor_window.push_back((x, residual));
        while self.floor_window.front().is_some_and(|&(fx, _)| fx < x - Self::FLOOR_WINDOW_S) {
            self.floor_window.pop_front();
        }
        self.line(x) + self.floor()
    }

    fn floor(&self) -> f64 {
        self.floor_window.front().map_or(0.0, |&(_, r)| r)
    }

    fn slope(&self) -> f64 {
        if self.sxx > 1e-9 { self.sxy / self.sxx } else { 1.0 }
    }

    fn line(&self, x: f64) -> f64 {
        self.mean_y + self.slope() * (x - self.mean_x)
    }

    /// The bridge clock's rate relative to the host's, minus one, in ppm.
    pub fn drift_ppm(&self) -> f64 {
        (1.0 / self.slope() - 1.0) * 1e6
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use bellows_model::sim::rng::SimRng;

    #[test]
    fn unwraps_the_32_bit_clock() {
        let mut c = ClockSync::new();
        assert_eq!(c.unwrap(0xFFFF_FF00), 0xFFFF_FF00);
        assert_eq!(c.unwrap(0x0000_0100), 0x1_0000_0100);
        assert_eq!(c.unwrap(0x0000_0200), 0x1_0000_0200);
    }

    /// Ten minutes at 500 samples/s with a bridge crystal 200 ppm fast, a
    /// transport delay of 0.3 ms plus up to 2 ms of jitter and occasional
    /// 20 ms stalls: the mapped acquisition time stays within 0.5 ms of truth.
    #[test]
    fn mapped_error_stays_bounded_over_minutes_of_drift() {
        let mut c = ClockSync::new();
        let mut rng = SimRng::new(11);
        let drift = 200e-6;
        let host_offset = 1234.5;
        let mut worst: f64 = 0.0;
        let n = 500 * 600;
        for i in 0..n {
            let t = f64::from(i) / 500.0; // true acquisition time
            let bridge_us = ((t * (1.0 + drift) + 7.0) * 1e6) as u64 as u32;
            let mut delay = 0.3e-3 + 2e-3 * rng.uniform();
            if i % 5000 == 17 {
                delay += 20e-3;
            }
            let mapped = c.observe(bridge_us, host_offset + t + delay);
            if t > 5.0 {
                worst = worst.max((mapped - (host_offset + t + 0.3e-3)).abs());
            }
        }
        assert!(worst < 0.5e-3, "worst mapped error {worst} s");
        assert!((c.drift_ppm() - 200.0).abs() < 5.0, "{}", c.drift_ppm());
    }
}
