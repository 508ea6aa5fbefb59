//! A hips2fits client (CDS): a sky image cut out of a HiPS survey on a gnomonic grid, as FITS,
//! for finding-chart backgrounds.

use std::io::Read;
use std::time::Duration;

use crate::CatalogError;

/// The CDS hips2fits service.
pub const HIPS2FITS: &str = "https://alasky.cds.unistra.fr/hips-image-services/hips2fits";

/// A hips2fits service.
#[derive(Debug, Clone)]
pub struct Hips2Fits {
    /// The service URL.
    pub base_url: String,
    /// The survey (e.g. CDS/P/DSS2/red).
    pub hips: String,
    /// Connection and read timeout.
    pub timeout: Duration,
}

impl Default for Hips2Fits {
    fn default() -> Self {
        Hips2Fits { base_url: HIPS2FITS.into(), hips: "CDS/P/DSS2/red".into(), timeout: Duration::from_secs(10) }
    }
}

/// A cut-out request: a TAN image centred on (ra, dec), `fov_deg` wide along its x axis,
/// rotated by `rotation_deg` (North towards East from up).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Cutout {
    /// Centre RA (deg).
    pub ra_deg: f64,
    /// Centre Dec (deg).
    pub dec_deg: f64,
    /// Field width (deg).
    pub fov_deg: f64,
    /// Image width (px).
    pub width: usize,
    /// Image height (px).
    pub height: usize,
    /// Rotation angle (deg).
    pub rotation_deg: f64,
}

impl Hips2Fits {
    /// A client for the service at `base_url`.
    pub fn new(base_url: &str) -> Self {
        Hips2Fits { base_url: base_url.trim_end_matches('/').to_string(), ..Hips2Fits::default() }
    }

    /// The request URL.
    pub fn url(&self, c: &Cutout) -> String {
        format!(
            "{}?hips={}&width={}&height={}&projection=TAN&fov={:.8}&ra={:.8}&dec={:.8}&rotation_angle={:.6}&format=fits",
            self.base_url,
            self.hips.replace('/', "%2F"),
            c.width,
            c.height,
            c.fov_deg,
            c.ra_deg,
            c.dec_deg,
            c.rotation_deg
        )
    }

    /// Fetch the cut-out: the FITS file's bytes (at most 64 MB).
    pub fn fetch(&self, c: &Cutout) -> Result<Vec<u8>, CatalogError> {
        if !(c.fov_deg > 0.0 && c.fov_deg < 10.0 && c.width > 0 && c.height > 0 && c.width * c.height <= 16 << 20) {
            return Err(CatalogError::BadQuery(format!("hips2fits cut-out {c:?} is out of range")));
        }
        let url = self.url(c);
        let agent = ureq::AgentBuilder::new().timeout_connect(self.timeout).timeout_read(self.timeout).build();
        match agent.get(&url).call() {
            Ok(r) => {
                let mut bytes = Vec::new();
                r.into_reader()
                    .take(64 << 20)
                    .read_to_end(&mut bytes)
                    .map_err(|e| CatalogError::Network { url: url.clone(), reason: e.to_string() })?;
                if !bytes.starts_with(b"SIMPLE") {
                    let start: String = String::from_utf8_lossy(&bytes[..bytes.len().min(200)]).into();
                    return Err(CatalogError::Http { url, status: 200, body: format!("not a FITS file: {start}") });
                }
                Ok(bytes)
            }
            Err(ureq::Error::Status(status, r)) => {
                let body: String = r.into_string().unwrap_or_default().chars().take(300).collect();
                Err(CatalogError::Http { url, status, body })
            }
            Err(e) => Err(CatalogError::Network { url, reason: e.to_string() }),
        }
    }
}
