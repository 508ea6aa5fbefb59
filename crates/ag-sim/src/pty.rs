//! The simulated TCS's end of the guide-packet link, on a pseudo-terminal: the AG opens the pty's
//! slave side as if it were the serial port (`ag_devices::link::SerialGuideLink`), and every
//! packet it sends is decoded, applied to the simulated TCS and answered ACK or NAK.

use std::io::{Read, Write};
use std::os::fd::FromRawFd;
use std::path::PathBuf;

use ag_devices::link::{PacketError, PacketScanner, ACK, NAK};
use ag_devices::Tcs;

use crate::tcs::SimTcs;

/// A pty whose master side the simulator reads.
pub struct PtyLink {
    master: std::fs::File,
    slave: std::fs::File,
    path: PathBuf,
}

impl PtyLink {
    /// Open a new pty pair (raw mode on the slave side).
    pub fn open() -> std::io::Result<Self> {
        let (mut m, mut s) = (0, 0);
        let mut name = [0 as libc::c_char; 128];
        // SAFETY: openpty writes two descriptors and a NUL-terminated name into our buffers.
        let rc = unsafe { libc::openpty(&mut m, &mut s, name.as_mut_ptr(), std::ptr::null(), std::ptr::null()) };
        if rc != 0 {
            return Err(std::io::Error::last_os_error());
        }
        // SAFETY: the descriptors are fresh and owned by nobody else.
        let (master, slave) = unsafe { (std::fs::File::from_raw_fd(m), std::fs::File::from_raw_fd(s)) };
        // SAFETY: openpty NUL-terminated the name within the buffer.
        let path = unsafe { std::ffi::CStr::from_ptr(name.as_ptr()) }.to_string_lossy().into_owned();
        ag_devices::link::raw_mode(&slave, std::time::Duration::from_secs(1))?;
        Ok(PtyLink { master, slave, path: PathBuf::from(path) })
    }

    /// The device the AG opens (e.g. /dev/pts/3).
    pub fn path(&self) -> &std::path::Path {
        &self.path
    }

    /// Receive packets and apply them to `tcs` until the other side closes; returns the number
    /// of corrections applied. Runs in the caller's thread (spawn it).
    pub fn serve(mut self, mut tcs: SimTcs) -> usize {
        // Keep our copy of the slave open so that the master does not see a hang-up between
        // clients.
        let _keep = &self.slave;
        let mut scanner = PacketScanner::default();
        let mut applied = 0;
        let mut chunk = [0u8; 256];
        loop {
            let n = match self.master.read(&mut chunk) {
                Ok(0) | Err(_) => return applied,
                Ok(n) => n,
            };
            for packet in scanner.push(&chunk[..n]) {
                let answer: Vec<u8> = match packet {
                    Ok(c) => match tcs.guide(c) {
                        Ok(()) => {
                            applied += 1;
                            vec![ACK]
                        }
                        Err(_) => vec![NAK, PacketError::Refused.code()],
                    },
                    Err(e) => vec![NAK, e.code()],
                };
                if self.master.write_all(&answer).is_err() {
                    return applied;
                }
            }
        }
    }
}
