//! An INDI CCD as the AG's [`Camera`]: `CCD_FRAME` for the window, `CCD_EXPOSURE` to expose,
//! the `CCD1` BLOB (FITS) for the frame, `CCD_ABORT_EXPOSURE` when the frame does not come.
//! The frame's header is the driver's own cards, then the AG's (AGMODE, AGPROF) and the
//! mount's, taken as the exposure starts.

use std::sync::Arc;
use std::time::Duration;

use ag_devices::{Camera, CardValue, DeviceError, ExposeRequest, Frame, Plate, Window};

use crate::protocol::Value;
use crate::{Client, IndiError};

/// The header cards the mount contributes (FLDRA, ... as `Tcs::header_cards`).
pub type CardSource = Box<dyn Fn() -> Result<Vec<(String, CardValue, String)>, DeviceError> + Send>;

/// An INDI CCD.
pub struct IndiCamera {
    client: Arc<Client>,
    device: String,
    profile_name: String,
    cards: CardSource,
    /// Beyond the exposure time, how long the frame may take to arrive (readout, transfer).
    pub readout_timeout: Duration,
    /// Timeout for property changes (the window).
    pub command_timeout: Duration,
    window: Option<Window>,
    /// The client's count of the driver's losses when last connected.
    losses: u64,
    reconnections: u64,
    /// The detector (CCD_INFO's size and pixel size) and the optics (SCOPE_INFO's focal length
    /// and aperture, if stated) as first found: what the AG's profile was made from.
    geometry: (usize, usize, f64),
    optics: Option<(f64, f64)>,
}

const DEV: &str = "INDI camera";

fn dev(e: IndiError) -> DeviceError {
    DeviceError { device: DEV, reason: e.to_string() }
}

impl IndiCamera {
    /// The CCD `device` on `client`, whose frames name the instrument profile `profile_name`,
    /// with the mount's cards from `cards`. Asks for its BLOBs.
    pub fn new(
        client: Arc<Client>,
        device: &str,
        profile_name: &str,
        cards: CardSource,
    ) -> Result<IndiCamera, DeviceError> {
        let t = Duration::from_secs(30);
        for p in ["CCD_EXPOSURE", "CCD1", "CCD_INFO"] {
            client.wait_for(device, p, t, "to be defined", |_| true).map_err(dev)?;
        }
        client.enable_blobs(device).map_err(dev)?;
        unbinned(&client, device, t)?;
        let geometry = usable_geometry(&client, device, t)?;
        let optics = optics_of(&client, device);
        Ok(IndiCamera {
            geometry,
            optics,
            device: device.to_string(),
            profile_name: profile_name.to_string(),
            cards,
            readout_timeout: Duration::from_secs(60),
            command_timeout: Duration::from_secs(10),
            window: None,
            losses: client.losses(device),
            reconnections: 0,
            client,
        })
    }

    /// The optics (focal length, aperture in mm) the frames must be drawn with: set back on a
    /// driver that returns without them (by default, SCOPE_INFO as first found).
    pub fn with_optics(mut self, focal_length_mm: f64, aperture_mm: f64) -> IndiCamera {
        self.optics = Some((focal_length_mm, aperture_mm));
        self
    }

    /// How many times the camera's driver went away and the camera was connected again.
    pub fn reconnections(&self) -> u64 {
        self.reconnections
    }

    /// A camera whose driver went away (stopped, killed, restarted by indiserver) is connected
    /// again once it is back, its BLOBs asked for again and its window forgotten (a new driver
    /// starts at full frame); while it is away, an error saying so at once. A driver that
    /// returns with another focal length (a restarted driver forgets it) has it set back, so
    /// that the frames match the profile; one with another detector is refused.
    fn ensure_connected(&mut self) -> Result<(), DeviceError> {
        let losses = self.client.losses(&self.device);
        if losses == self.losses && self.client.is_connected(&self.device) {
            return Ok(());
        }
        if self.client.get(&self.device, "CONNECTION").is_none() {
            return Err(DeviceError {
                device: DEV,
                reason: format!("{} is not on the INDI server (its driver stopped?)", self.device),
            });
        }
        self.client.connect_device(&self.device, self.command_timeout).map_err(dev)?;
        for p in ["CCD_EXPOSURE", "CCD1", "CCD_INFO"] {
            self.client.wait_for(&self.device, p, self.command_timeout, "to be defined", |_| true).map_err(dev)?;
        }
        unbinned(&self.client, &self.device, self.command_timeout)?;
        // A freshly connected driver states its detector a moment after defining CCD_INFO.
        let geometry = usable_geometry(&self.client, &self.device, self.command_timeout)?;
        if geometry != self.geometry {
            return Err(DeviceError {
                device: DEV,
                reason: format!(
                    "{} came back with another detector ({geometry:?}, was {:?}: columns, rows, pixel um): \
                     frames refused",
                    self.device, self.geometry
                ),
            });
        }
        if let Some((focal, aperture)) = self.optics {
            if optics_of(&self.client, &self.device) != self.optics {
                let els = [("FOCAL_LENGTH", Value::Number(focal)), ("APERTURE", Value::Number(aperture))];
                self.client.change(&self.device, "SCOPE_INFO", &els, self.command_timeout).map_err(dev)?;
            }
        }
        self.client.enable_blobs(&self.device).map_err(dev)?;
        self.window = None;
        if losses != self.losses {
            self.reconnections += 1;
        }
        self.losses = losses;
        Ok(())
    }

    /// The detector's size (CCD_INFO's CCD_MAX_X, CCD_MAX_Y) and pixel size (um).
    pub fn geometry(&self) -> Result<(usize, usize, f64), DeviceError> {
        let n = |e: &str| {
            self.client.number(&self.device, "CCD_INFO", e).filter(|v| v.is_finite() && *v > 0.0).ok_or_else(|| {
                DeviceError { device: DEV, reason: format!("{}.CCD_INFO has no usable {e}", self.device) }
            })
        };
        Ok((n("CCD_MAX_X")? as usize, n("CCD_MAX_Y")? as usize, n("CCD_PIXEL_SIZE_X")?))
    }

    fn set_window(&mut self, w: Option<Window>) -> Result<Window, DeviceError> {
        let (nx, ny, _) = self.geometry()?;
        let want = w.unwrap_or(Window { x0: 0, y0: 0, nx, ny });
        if want.nx == 0 || want.ny == 0 || want.x0.saturating_add(want.nx) > nx || want.y0.saturating_add(want.ny) > ny
        {
            return Err(DeviceError {
                device: DEV,
                reason: format!("window {want:?} is not on the {nx} x {ny} detector"),
            });
        }
        if self.window != Some(want) && self.client.get(&self.device, "CCD_FRAME").is_some() {
            let els = [
                ("X", Value::Number(want.x0 as f64)),
                ("Y", Value::Number(want.y0 as f64)),
                ("WIDTH", Value::Number(want.nx as f64)),
                ("HEIGHT", Value::Number(want.ny as f64)),
            ];
            self.client.change(&self.device, "CCD_FRAME", &els, self.command_timeout).map_err(dev)?;
        }
        self.window = Some(want);
        Ok(want)
    }

    fn abort(&self) {
        if self.client.get(&self.device, "CCD_ABORT_EXPOSURE").is_some() {
            let _ = self.client.start_change(&self.device, "CCD_ABORT_EXPOSURE", &[("ABORT", Value::Switch(true))]);
        }
    }
}

/// The profile is for unbinned pixels: a camera binned (CCD_BINNING) is set to 1 x 1.
fn unbinned(client: &Client, device: &str, t: Duration) -> Result<(), DeviceError> {
    let Some(h) = client.get(device, "CCD_BINNING") else { return Ok(()) };
    if h.vector.number("HOR_BIN") == Some(1.0) && h.vector.number("VER_BIN") == Some(1.0) {
        return Ok(());
    }
    let els = [("HOR_BIN", Value::Number(1.0)), ("VER_BIN", Value::Number(1.0))];
    client.change(device, "CCD_BINNING", &els, t).map_err(dev)?;
    // The answer taken may be a late echo of an earlier change: wait for the values asked.
    let one =
        |h: &crate::client::Held| h.vector.number("HOR_BIN") == Some(1.0) && h.vector.number("VER_BIN") == Some(1.0);
    client.wait_for(device, "CCD_BINNING", t, "to be 1 x 1", one).map_err(dev)?;
    Ok(())
}

/// CCD_INFO's size and pixel size once the driver states them (non-zero), within `t`.
fn usable_geometry(client: &Client, device: &str, t: Duration) -> Result<(usize, usize, f64), DeviceError> {
    let h = client
        .wait_for(device, "CCD_INFO", t, "to state the detector's size", |h| {
            ["CCD_MAX_X", "CCD_MAX_Y", "CCD_PIXEL_SIZE_X"]
                .iter()
                .all(|e| h.vector.number(e).is_some_and(|v| v.is_finite() && v > 0.0))
        })
        .map_err(dev)?;
    let n = |e: &str| h.vector.number(e).unwrap_or(0.0);
    Ok((n("CCD_MAX_X") as usize, n("CCD_MAX_Y") as usize, n("CCD_PIXEL_SIZE_X")))
}

/// SCOPE_INFO's focal length and aperture (mm), if the driver has them and states a focal length.
fn optics_of(client: &Client, device: &str) -> Option<(f64, f64)> {
    let h = client.get(device, "SCOPE_INFO")?;
    let focal = h.vector.number("FOCAL_LENGTH").filter(|f| f.is_finite() && *f > 0.0)?;
    Some((focal, h.vector.number("APERTURE").filter(|a| a.is_finite()).unwrap_or(0.0)))
}

fn card_of(v: &ag_imaging::fits::Value) -> CardValue {
    use ag_imaging::fits::Value as V;
    match v {
        V::Logical(b) => CardValue::Bool(*b),
        V::Int(i) => CardValue::Int(*i),
        V::Float(f) => CardValue::Real(*f),
        V::Str(s) => CardValue::Text(s.clone()),
    }
}

/// Cards the FITS structure owns, not passed on.
const STRUCTURAL: &[&str] = &["SIMPLE", "BITPIX", "NAXIS", "NAXIS1", "NAXIS2", "EXTEND", "BZERO", "BSCALE", "END"];

impl Camera for IndiCamera {
    fn expose(&mut self, r: &ExposeRequest) -> Result<Frame, DeviceError> {
        self.ensure_connected()?;
        let held = self
            .client
            .get(&self.device, "CCD_EXPOSURE")
            .ok_or_else(|| dev(IndiError::Missing(format!("{}.CCD_EXPOSURE", self.device))))?;
        let range = held.vector.elements.iter().find(|e| e.name == "CCD_EXPOSURE_VALUE").and_then(|e| e.range);
        if !r.exposure_s.is_finite()
            || r.exposure_s < 0.0
            || range.is_some_and(|(lo, hi)| r.exposure_s < lo || r.exposure_s > hi)
        {
            return Err(DeviceError {
                device: DEV,
                reason: format!("exposure {} s is outside the camera's range {range:?}", r.exposure_s),
            });
        }
        let window = self.set_window(r.window)?;
        let mount_cards = (self.cards)()?;
        let before = self.client.updates(&self.device, "CCD1").unwrap_or(0);
        self.client
            .start_change(&self.device, "CCD_EXPOSURE", &[("CCD_EXPOSURE_VALUE", Value::Number(r.exposure_s))])
            .map_err(dev)?;
        // Checked finite and non-negative above; a driver that states no range could still be
        // asked for an exposure no Duration holds.
        let wait = Duration::try_from_secs_f64(r.exposure_s).map_err(|_| DeviceError {
            device: DEV,
            reason: format!("exposure {} s is too long to wait for", r.exposure_s),
        })? + self.readout_timeout;
        let frame = self.client.wait_for(&self.device, "CCD1", wait, "to send the frame", |h| h.updates > before);
        let blob = match frame {
            Ok(h) => h.vector,
            Err(e) => {
                self.abort();
                return Err(dev(e));
            }
        };
        let Some(Value::Blob { format, data }) = blob.get("CCD1") else {
            return Err(DeviceError { device: DEV, reason: format!("{}.CCD1 carried no BLOB", self.device) });
        };
        if !format.starts_with(".fits") || format.ends_with(".z") {
            return Err(DeviceError {
                device: DEV,
                reason: format!("{}.CCD1 is {format:?}, not an uncompressed FITS", self.device),
            });
        }
        let image = ag_imaging::read_image(data).map_err(|e| DeviceError {
            device: DEV,
            reason: format!("{}.CCD1 is not a usable FITS image: {e}", self.device),
        })?;
        if (image.nx, image.ny) != (window.nx, window.ny) {
            return Err(DeviceError {
                device: DEV,
                reason: format!(
                    "{}: a {} x {} frame, the window asked for {} x {}",
                    self.device, image.nx, image.ny, window.nx, window.ny
                ),
            });
        }
        let mut header: Vec<(String, CardValue, String)> = image
            .header
            .cards()
            .filter(|(k, _, _)| !STRUCTURAL.contains(k))
            .filter_map(|(k, v, c)| v.map(|v| (k.to_string(), card_of(v), c.to_string())))
            .collect();
        let mut set = |k: &str, v: CardValue, c: &str| match header.iter_mut().find(|x| x.0 == k) {
            Some(x) => *x = (k.to_string(), v, c.to_string()),
            None => header.push((k.to_string(), v, c.to_string())),
        };
        set("EXPTIME", CardValue::Real(r.exposure_s), "exposure time (s)");
        set("AGMODE", CardValue::Text("LIFU".into()), "imaging guider (the LIFU path of the AG)");
        set("AGPROF", CardValue::Text(self.profile_name.clone()), "instrument profile");
        set("WINX0", CardValue::Int(window.x0 as i64), "window's first column");
        set("WINY0", CardValue::Int(window.y0 as i64), "window's first row");
        for (k, v, c) in mount_cards {
            set(&k, v, &c);
        }
        Ok(Frame { nx: image.nx, ny: image.ny, data: image.data, header })
    }

    fn set_lamp(&mut self, _on: bool) -> Result<(), DeviceError> {
        Err(DeviceError { device: DEV, reason: "an INDI CCD has no calibration lamp".into() })
    }

    fn select_plate(&mut self, _plate: Plate) -> Result<(), DeviceError> {
        Err(DeviceError { device: DEV, reason: "an INDI CCD has no MOS plates".into() })
    }
}
