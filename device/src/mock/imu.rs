//! An emulated Yost 3-Space IMU on the distal plate (see [`crate::yost`]).
//!
//! Mounting and axes: the sensor frame is the distal plate's frame (the
//! deployment configures the sensor's axis order so, command 0x74 on the real
//! part), and the sensor was tared with the joint straight, so the tared
//! quaternion is the plate's rotation relative to the base, in base axes.
//! Command 0x60 re-tares at the present reading. The reading carries the
//! simulated IMU's noise and bias (`bellows_model::sim::imu`).

use nalgebra::UnitQuaternion;

use crate::yost::{self, cmd, header};

/// The emulated sensor's state.
#[derive(Debug, Clone)]
pub struct MockImu {
    buf: Vec<u8>,
    out: Vec<u8>,
    header_bits: u32,
    tare: UnitQuaternion<f64>,
    slots: [u8; 8],
    interval_us: u32,
    duration_us: u32,
    delay_us: u32,
    streaming: Option<(f64, f64)>,
    serial: u32,
    /// Commands dropped for a bad checksum.
    pub checksum_errors: u64,
}

impl Default for MockImu {
    fn default() -> Self {
        MockImu {
            buf: Vec::new(),
            out: Vec::new(),
            header_bits: 0,
            tare: UnitQuaternion::identity(),
            slots: [0xFF; 8],
            interval_us: 10_000,
            duration_us: u32::MAX,
            delay_us: 0,
            streaming: None,
            serial: 0x3553_0001,
            checksum_errors: 0,
        }
    }
}

impl MockImu {
    /// A sensor at power-up.
    pub fn new() -> Self {
        Self::default()
    }

    /// Bytes queued for the host.
    pub fn take_output(&mut self) -> Vec<u8> {
        std::mem::take(&mut self.out)
    }

    fn write_reply(&mut self, with_header: bool, echo: u8, ok: bool, data: &[u8], now_s: f64) {
        if with_header || echo == 0xFF && self.header_bits != 0 {
            let bits = self.header_bits;
            if bits & header::SUCCESS != 0 {
                self.out.push(u8::from(!ok));
            }
            if bits & header::TIMESTAMP != 0 {
                self.out.extend_from_slice(&(((now_s * 1e6) as u64 & 0xFFFF_FFFF) as u32).to_be_bytes());
            }
            if bits & header::ECHO != 0 {
                self.out.push(echo);
            }
            if bits & header::CHECKSUM != 0 {
                self.out.push(yost::checksum(data));
            }
            if bits & header::LOGICAL_ID != 0 {
                self.out.push(0);
            }
            if bits & header::SERIAL != 0 {
                self.out.extend_from_slice(&self.serial.to_be_bytes());
            }
            if bits & header::LENGTH != 0 {
                self.out.push(data.len() as u8);
            }
        }
        self.out.extend_from_slice(data);
    }

    fn data_for(&self, command: u8, reading: &UnitQuaternion<f64>) -> Option<Vec<u8>> {
        let tared = self.tare.inverse() * reading;
        Some(match command {
            cmd::TARED_QUATERNION => yost::quaternion_to_bytes(&tared).to_vec(),
            cmd::UNTARED_QUATERNION => yost::quaternion_to_bytes(reading).to_vec(),
            cmd::TARED_EULER => {
                // YXZ decomposition (the default order 0x5), pitch, yaw, roll as floats.
                let (roll, pitch, yaw) = tared.euler_angles();
                [pitch, yaw, roll].iter().flat_map(|v| (*v as f32).to_be_bytes()).collect()
            }
            cmd::GET_HEADER => self.header_bits.to_be_bytes().to_vec(),
            cmd::SERIAL_NUMBER => self.serial.to_be_bytes().to_vec(),
            cmd::FIRMWARE_VERSION => pad(b"bellows-mock", 12),
            cmd::HARDWARE_VERSION => pad(b"TSS-MUSB emulated by bellows", 32),
            _ => return None,
        })
    }

    /// Bytes from the host. `reading` is the sensor's present (untared) orientation.
    pub fn receive(&mut self, bytes: &[u8], now_s: f64, reading: UnitQuaternion<f64>) {
        self.buf.extend_from_slice(bytes);
        loop {
            // Resynchronise on a start byte.
            let Some(start) = self.buf.iter().position(|&b| b == yost::START || b == yost::START_WITH_HEADER) else {
                self.buf.clear();
                return;
            };
            self.buf.drain(..start);
            if self.buf.len() < 3 {
                return;
            }
            let command = self.buf[1];
            let need = 3 + yost::command_data_len(command);
            if self.buf.len() < need {
                return;
            }
            let packet: Vec<u8> = self.buf.drain(..need).collect();
            let with_header = packet[0] == yost::START_WITH_HEADER;
            if yost::checksum(&packet[1..need - 1]) != packet[need - 1] {
                self.checksum_errors += 1;
                continue;
            }
            let data = &packet[2..need - 1];
            self.execute(command, data, with_header, now_s, reading);
        }
    }

    fn execute(&mut self, command: u8, data: &[u8], with_header: bool, now_s: f64, reading: UnitQuaternion<f64>) {
        let be = |i: usize| u32::from_be_bytes([data[i], data[i + 1], data[i + 2], data[i + 3]]);
        let mut ok = true;
        match command {
            cmd::TARE => self.tare = reading,
            cmd::SET_HEADER => self.header_bits = be(0) & 0x7F,
            cmd::SET_STREAMING_SLOTS => self.slots.copy_from_slice(&data[..8]),
            cmd::SET_STREAMING_TIMING => {
                self.interval_us = be(0);
                self.duration_us = be(4);
                self.delay_us = be(8);
            }
            cmd::START_STREAMING => {
                let begin = now_s + f64::from(self.delay_us) * 1e-6;
                let end = if self.duration_us == u32::MAX { f64::INFINITY } else { begin + f64::from(self.duration_us) * 1e-6 };
                self.streaming = Some((begin, end));
            }
            cmd::STOP_STREAMING => self.streaming = None,
            c => match self.data_for(c, &reading) {
                Some(d) => {
                    self.write_reply(with_header, c, true, &d, now_s);
                    return;
                }
                None => ok = false,
            },
        }
        // Commands without data answer only when a header was asked for.
        if with_header {
            self.write_reply(true, command, ok, &[], now_s);
        }
    }

    /// Emits streamed packets due by `now_s`.
    pub fn poll(&mut self, now_s: f64, reading: UnitQuaternion<f64>) {
        let Some((next, end)) = self.streaming else { return };
        if now_s < next {
            return;
        }
        if now_s > end {
            self.streaming = None;
            return;
        }
        let mut data = Vec::new();
        for &slot in self.slots.iter().filter(|&&s| s != 0xFF) {
            if let Some(d) = self.data_for(slot, &reading) {
                data.extend_from_slice(&d);
            }
        }
        self.write_reply(false, 0xFF, true, &data, now_s);
        // An interval of 0 means as fast as possible; the emulation caps it at 1 kHz.
        let interval = (f64::from(self.interval_us) * 1e-6).max(1e-3);
        let mut n = next + interval;
        if n <= now_s {
            n = now_s + interval;
        }
        self.streaming = Some((n, end));
    }

    /// When the next streamed packet is due, host seconds.
    pub fn next_deadline_s(&self) -> f64 {
        self.streaming.map_or(f64::INFINITY, |(n, _)| n)
    }
}

fn pad(s: &[u8], n: usize) -> Vec<u8> {
    let mut v = s.to_vec();
    v.resize(n, b' ');
    v
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    #[test]
    fn answers_the_real_command_bytes() {
        let mut imu = MockImu::new();
        let truth = UnitQuaternion::from_axis_angle(&Vector3::y_axis(), 0.3);
        // F7 00 00: tared orientation as quaternion, no header.
        imu.receive(&[0xF7, 0x00, 0x00], 0.0, truth);
        let out = imu.take_output();
        assert_eq!(out.len(), 16);
        let q = yost::quaternion_from_bytes(&out).expect("unit");
        assert!(q.angle_to(&truth) < 1e-6);
        // Tare (F7 60 60), then the tared orientation is the identity.
        imu.receive(&[0xF7, 0x60, 0x60, 0xF7, 0x00, 0x00], 0.1, truth);
        let q = yost::quaternion_from_bytes(&imu.take_output()).expect("unit");
        assert!(q.angle() < 1e-6);
        // A bad checksum is ignored.
        imu.receive(&[0xF7, 0x00, 0x01], 0.2, truth);
        assert!(imu.take_output().is_empty());
        assert_eq!(imu.checksum_errors, 1);
    }

    #[test]
    fn header_and_streaming() {
        let mut imu = MockImu::new();
        let q = UnitQuaternion::identity();
        imu.receive(&yost::encode_command(yost::START, cmd::SET_HEADER, &0x47u32.to_be_bytes()), 0.0, q);
        imu.receive(&yost::encode_command(yost::START_WITH_HEADER, cmd::SERIAL_NUMBER, &[]), 0.0, q);
        let out = imu.take_output();
        // success, timestamp, echo, checksum, then 4 data bytes... plus the length byte (0x40).
        assert_eq!(out.len(), yost::header_len(0x47) + 4);
        assert_eq!(out[0], 0, "success");
        assert_eq!(out[5], cmd::SERIAL_NUMBER, "echo");
        let mut slots = [0xFF; 8];
        slots[0] = cmd::TARED_QUATERNION;
        imu.receive(&yost::encode_command(yost::START, cmd::SET_STREAMING_SLOTS, &slots), 0.0, q);
        let timing: Vec<u8> = [10_000u32, u32::MAX, 0].iter().flat_map(|v| v.to_be_bytes()).collect();
        imu.receive(&yost::encode_command(yost::START, cmd::SET_STREAMING_TIMING, &timing), 0.0, q);
        imu.receive(&yost::encode_command(yost::START, cmd::START_STREAMING, &[]), 0.0, q);
        let mut packets = 0;
        let mut t = 0.0;
        while t < 0.1 {
            imu.poll(t, q);
            t += 0.001;
        }
        let out = imu.take_output();
        let per = yost::header_len(0x47) + 16;
        packets += out.len() / per;
        assert_eq!(out.len() % per, 0);
        assert!((9..=11).contains(&packets), "{packets}");
        assert_eq!(out[5], 0xFF, "streamed data echoes 0xFF");
        imu.receive(&[0xF7, 0x56, 0x56], 0.1, q);
        imu.poll(0.2, q);
        assert!(imu.take_output().is_empty());
    }
}
