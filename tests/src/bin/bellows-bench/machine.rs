//! The floors under the streaming tail: the pty path alone, and the machine's own stalls.

use super::*;

pub(crate) fn pty(rate: f64, seconds: f64, json_out: bool) -> Result<()> {
    use std::io::Write;
    use tokio::io::AsyncReadExt;
    if !(rate > 0.0 && rate <= 10_000.0 && seconds > 0.0 && seconds <= 3600.0) {
        bail!("--rate must be in (0, 10000] and --seconds in (0, 3600]");
    }
    let (mut master, slave) = serialport::TTYPort::pair().context("opening a pty")?;
    let path = serialport::SerialPort::name(&slave).context("the pty slave has no name")?;
    // The slave was opened exclusively; close it so it can be opened as a port.
    drop(slave);
    let n = (rate * seconds).round() as usize;
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
    let reader = std::thread::spawn(move || -> Result<Vec<f64>> {
        rt.block_on(async move {
            let mut port = tokio_serial::SerialStream::open(&tokio_serial::new(path, 921_600)).context("opening the slave")?;
            let (mut lat, mut pending, mut buf) = (Vec::with_capacity(n), Vec::new(), [0u8; 4096]);
            while lat.len() < n {
                let got = tokio::time::timeout(Duration::from_secs(2), port.read(&mut buf)).await.context("no bytes for 2 s")??;
                let now = SystemTime::now();
                pending.extend_from_slice(&buf[..got]);
                while pending.len() >= 32 {
                    let stamp: [u8; 16] = pending[..16].try_into().context("16 bytes")?;
                    pending.drain(..32);
                    let sent = SystemTime::UNIX_EPOCH + Duration::from_nanos(u128::from_le_bytes(stamp) as u64);
                    lat.push(now.duration_since(sent).map(|d| d.as_secs_f64() * 1e6).unwrap_or(0.0));
                }
            }
            Ok(lat)
        })
    });
    // Let the reader open the port before the first write.
    std::thread::sleep(Duration::from_millis(200));
    let start = Instant::now();
    for i in 0..n {
        let due = start + Duration::from_secs_f64(i as f64 / rate);
        if let Some(wait) = due.checked_duration_since(Instant::now()) {
            std::thread::sleep(wait);
        }
        let mut frame = [0u8; 32];
        let now = SystemTime::now().duration_since(SystemTime::UNIX_EPOCH)?.as_nanos();
        frame[..16].copy_from_slice(&now.to_le_bytes());
        master.write_all(&frame).context("writing the pty")?;
    }
    let lat = reader.join().map_err(|_| anyhow::anyhow!("the reader panicked"))??;
    let max_us = lat.iter().copied().max_by(f64::total_cmp).unwrap_or(f64::NAN);
    let report = json!({ "rate_hz": rate, "writes": n, "max_us": max_us });
    print_report(&with_fields(report, [tail_fields("", lat)]), json_out)
}

pub(crate) fn stall(threads: usize, seconds: f64, json_out: bool) -> Result<()> {
    if !(seconds > 0.0 && seconds <= 3600.0) {
        bail!("--seconds must be in (0, 3600]");
    }
    let threads = if threads == 0 { std::thread::available_parallelism().map_or(1, usize::from) } else { threads };
    let run = Duration::from_secs_f64(seconds);
    // Gaps of 50 µs or more are kept: shorter ones are interrupts and the
    // clock read itself, and are counted only in the total.
    let spin = move || {
        let start = Instant::now();
        let (mut last, mut gaps) = (start, Vec::new());
        loop {
            let now = Instant::now();
            let gap = now - last;
            if gap >= Duration::from_micros(50) {
                gaps.push(gap.as_secs_f64() * 1e6);
            }
            last = now;
            if now - start >= run {
                return gaps;
            }
        }
    };
    let handles: Vec<_> = (0..threads).map(|_| std::thread::spawn(spin)).collect();
    let mut gaps = Vec::new();
    for h in handles {
        gaps.extend(h.join().map_err(|_| anyhow::anyhow!("a spinning thread panicked"))?);
    }
    gaps.sort_by(f64::total_cmp);
    let over = |us: f64| gaps.iter().filter(|&&g| g > us).count();
    let thread_seconds = threads as f64 * seconds;
    let report = json!({
        "threads": threads,
        "seconds": seconds,
        "gaps_over_100us_per_s": over(100.0) as f64 / thread_seconds,
        "gaps_over_1ms_per_s": over(1000.0) as f64 / thread_seconds,
        "gaps_over_1ms": over(1000.0),
        "gaps_over_2ms": over(2000.0),
        "gaps_over_5ms": over(5000.0),
        "max_gap_us": gaps.last().copied().unwrap_or(0.0),
        "stalled_percent": gaps.iter().sum::<f64>() / 1e6 / thread_seconds * 100.0,
    });
    print_report(&report, json_out)
}
