//! The guide-correction packet link: the AG sends each correction to the TCS as a 16-byte packet
//! over a serial line (at the WHT, a dedicated link; here also an emulated one on a pty).
//!
//! # Packet format
//! | bytes | content |
//! |---|---|
//! | 0 | STX, 0x02 |
//! | 1 | `G` (0x47): guide correction |
//! | 2-5 | dx, East, milliarcseconds, i32 little-endian |
//! | 6-9 | dy, North, milliarcseconds, i32 little-endian |
//! | 10-13 | drot, micro-degrees, i32 little-endian |
//! | 14 | checksum: XOR of bytes 1-13 |
//! | 15 | ETX, 0x03 |
//!
//! The receiver answers one byte, ACK (0x06), or two, NAK (0x15) and a reason: 1 bad framing,
//! 2 bad checksum, 3 refused by the TCS (guide loop open, limits): exactly one answer per 16
//! bytes from an STX (a bad packet is dropped whole). A receiver that loses sync discards bytes
//! up to the next STX; the sender discards unread input before each packet, so a late answer is
//! never taken for the next packet's. Values beyond the i32 range (2147 arcsec, 2147 deg) are
//! refused by the encoder, never clipped.

use std::io::{Read, Write};
use std::time::Duration;

use crate::{DeviceError, GuideCorrection};

/// Packet length in bytes.
pub const PACKET_LEN: usize = 16;
/// Start of packet.
pub const STX: u8 = 0x02;
/// End of packet.
pub const ETX: u8 = 0x03;
/// Accepted.
pub const ACK: u8 = 0x06;
/// Refused (followed by a reason byte).
pub const NAK: u8 = 0x15;

/// Why a packet was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PacketError {
    /// Wrong start, type or end byte.
    Framing,
    /// Checksum mismatch.
    Checksum,
    /// The TCS refused the correction.
    Refused,
}

impl PacketError {
    /// The NAK reason byte.
    pub fn code(self) -> u8 {
        match self {
            PacketError::Framing => 1,
            PacketError::Checksum => 2,
            PacketError::Refused => 3,
        }
    }

    /// From a NAK reason byte.
    pub fn from_code(c: u8) -> Option<Self> {
        match c {
            1 => Some(PacketError::Framing),
            2 => Some(PacketError::Checksum),
            3 => Some(PacketError::Refused),
            _ => None,
        }
    }
}

fn scaled(name: &str, v: f64, scale: f64) -> Result<i32, DeviceError> {
    let x = (v * scale).round();
    // The whole i32 range, as `decode` reads it (a fuzz run found i32::MIN decoded and not
    // encodable); the TCS's own limits refuse such values long before.
    if !x.is_finite() || x < i32::MIN as f64 || x > i32::MAX as f64 {
        return Err(DeviceError { device: "guide link", reason: format!("{name} = {v} does not fit a packet") });
    }
    Ok(x as i32)
}

/// Encode a correction.
pub fn encode(c: &GuideCorrection) -> Result<[u8; PACKET_LEN], DeviceError> {
    let mut p = [0u8; PACKET_LEN];
    p[0] = STX;
    p[1] = b'G';
    p[2..6].copy_from_slice(&scaled("dx (arcsec)", c.dx_arcsec, 1e3)?.to_le_bytes());
    p[6..10].copy_from_slice(&scaled("dy (arcsec)", c.dy_arcsec, 1e3)?.to_le_bytes());
    p[10..14].copy_from_slice(&scaled("drot (deg)", c.drot_deg, 1e6)?.to_le_bytes());
    p[14] = p[1..14].iter().fold(0, |a, b| a ^ b);
    p[15] = ETX;
    Ok(p)
}

/// Decode a packet.
pub fn decode(p: &[u8; PACKET_LEN]) -> Result<GuideCorrection, PacketError> {
    if p[0] != STX || p[1] != b'G' || p[15] != ETX {
        return Err(PacketError::Framing);
    }
    if p[1..14].iter().fold(0, |a, b| a ^ b) != p[14] {
        return Err(PacketError::Checksum);
    }
    let i = |k: usize| i32::from_le_bytes([p[k], p[k + 1], p[k + 2], p[k + 3]]) as f64;
    Ok(GuideCorrection { dx_arcsec: i(2) / 1e3, dy_arcsec: i(6) / 1e3, drot_deg: i(10) / 1e6 })
}

/// The AG's end of a serial guide link (a tty device: a real serial port or an emulated pty).
pub struct SerialGuideLink {
    port: std::fs::File,
    path: String,
}

impl SerialGuideLink {
    /// Open a tty in raw mode, with `timeout` for every answer.
    pub fn open(path: &str, timeout: Duration) -> Result<Self, DeviceError> {
        let e = |r: String| DeviceError { device: "guide link", reason: format!("{path}: {r}") };
        let port = std::fs::OpenOptions::new().read(true).write(true).open(path).map_err(|x| e(x.to_string()))?;
        raw_mode(&port, timeout).map_err(|x| e(x.to_string()))?;
        Ok(SerialGuideLink { port, path: path.to_string() })
    }

    /// Send a correction and wait for the receiver's answer.
    pub fn send(&mut self, c: &GuideCorrection) -> Result<(), DeviceError> {
        let e = |r: String| DeviceError { device: "guide link", reason: format!("{}: {r}", self.path) };
        let packet = encode(c)?;
        // Resynchronise: whatever is waiting unread is a late answer to an earlier packet (one
        // that timed out), never this one's; discard it so this packet's answer is the next byte.
        {
            use std::os::fd::AsRawFd;
            // SAFETY: tcflush on a descriptor we own; it only discards queued input.
            unsafe { libc::tcflush(self.port.as_raw_fd(), libc::TCIFLUSH) };
        }
        self.port.write_all(&packet).map_err(|x| e(format!("sending: {x}")))?;
        let mut b = [0u8; 1];
        let n = self.port.read(&mut b).map_err(|x| e(format!("no answer: {x}")))?;
        match (n, b[0]) {
            (0, _) => Err(e("no answer within the timeout".into())),
            (_, ACK) => Ok(()),
            (_, NAK) => {
                let mut r = [0u8; 1];
                let reason = match self.port.read(&mut r) {
                    Ok(1) => PacketError::from_code(r[0]).map(|p| format!("{p:?}")).unwrap_or(format!("code {}", r[0])),
                    _ => "no reason byte".into(),
                };
                Err(e(format!("correction refused: {reason}")))
            }
            (_, other) => Err(e(format!("unexpected answer byte 0x{other:02x}"))),
        }
    }
}

/// The receiving end's framing of a byte stream into packets: resynchronise on STX, take 16
/// bytes, decode; a bad packet is dropped whole, so there is exactly one answer per packet
/// (a sender that reads one answer per packet never meets a second answer to one).
#[derive(Debug, Default)]
pub struct PacketScanner {
    buf: Vec<u8>,
}

impl PacketScanner {
    /// Take bytes; each complete packet's correction, or why it is refused (its NAK).
    pub fn push(&mut self, bytes: &[u8]) -> Vec<Result<GuideCorrection, PacketError>> {
        self.buf.extend_from_slice(bytes);
        let mut out = Vec::new();
        loop {
            match self.buf.iter().position(|&b| b == STX) {
                Some(0) => {}
                Some(k) => {
                    self.buf.drain(..k);
                }
                None => {
                    self.buf.clear();
                    break;
                }
            }
            if self.buf.len() < PACKET_LEN {
                break;
            }
            let mut p = [0u8; PACKET_LEN];
            p.copy_from_slice(&self.buf[..PACKET_LEN]);
            self.buf.drain(..PACKET_LEN);
            out.push(decode(&p));
        }
        out
    }
}

/// Put a tty in raw mode with a read timeout (VTIME, tenths of a second).
pub fn raw_mode(f: &std::fs::File, timeout: Duration) -> std::io::Result<()> {
    use std::os::fd::AsRawFd;
    // SAFETY: termios is plain data; tcgetattr fills it from a valid descriptor we own.
    unsafe {
        let mut t: libc::termios = std::mem::zeroed();
        if libc::tcgetattr(f.as_raw_fd(), &mut t) != 0 {
            return Err(std::io::Error::last_os_error());
        }
        libc::cfmakeraw(&mut t);
        t.c_cc[libc::VMIN] = 0;
        t.c_cc[libc::VTIME] = (timeout.as_millis() / 100).clamp(1, 255) as libc::cc_t;
        if libc::tcsetattr(f.as_raw_fd(), libc::TCSANOW, &t) != 0 {
            return Err(std::io::Error::last_os_error());
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn packets_round_trip_and_damage_is_named() {
        let c = GuideCorrection { dx_arcsec: -0.123, dy_arcsec: 4.567, drot_deg: -0.001234 };
        let p = encode(&c).unwrap();
        let d = decode(&p).unwrap();
        assert!((d.dx_arcsec - c.dx_arcsec).abs() < 1e-9 && (d.dy_arcsec - c.dy_arcsec).abs() < 1e-9);
        assert!((d.drot_deg - c.drot_deg).abs() < 1e-12);
        let mut bad = p;
        bad[5] ^= 0x10;
        assert_eq!(decode(&bad), Err(PacketError::Checksum));
        let mut bad = p;
        bad[15] = 0;
        assert_eq!(decode(&bad), Err(PacketError::Framing));
        assert!(encode(&GuideCorrection { dx_arcsec: f64::NAN, dy_arcsec: 0.0, drot_deg: 0.0 }).is_err());
        assert!(encode(&GuideCorrection { dx_arcsec: 3e6, dy_arcsec: 0.0, drot_deg: 0.0 })
            .unwrap_err()
            .reason
            .contains("does not fit"));
    }
}
