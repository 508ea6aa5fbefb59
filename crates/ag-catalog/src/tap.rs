//! A TAP (Table Access Protocol) client: one synchronous ADQL cone query, CSV answer.

use std::time::Duration;

use crate::csvfile::parse;
use crate::{check_cone, CatalogError, CatalogueSource, GaiaStar};

/// The Gaia archive's TAP service.
pub const GAIA_ARCHIVE_TAP: &str = "https://gea.esac.esa.int/tap-server/tap";

/// A TAP service holding Gaia DR3 (`gaiadr3.gaia_source` by default).
#[derive(Debug, Clone)]
pub struct TapClient {
    /// Base URL of the service (the `/sync` endpoint is appended).
    pub base_url: String,
    /// The table to query.
    pub table: String,
    /// Connection and read timeout.
    pub timeout: Duration,
    /// At most this many rows (TOP n).
    pub max_rows: usize,
}

impl Default for TapClient {
    fn default() -> Self {
        TapClient {
            base_url: GAIA_ARCHIVE_TAP.into(),
            table: "gaiadr3.gaia_source".into(),
            timeout: Duration::from_secs(20),
            max_rows: 20000,
        }
    }
}

impl TapClient {
    /// A client for the service at `base_url`.
    pub fn new(base_url: &str) -> Self {
        TapClient { base_url: base_url.trim_end_matches('/').to_string(), ..TapClient::default() }
    }

    /// The ADQL of a cone query.
    pub fn adql(&self, ra_deg: f64, dec_deg: f64, radius_deg: f64, g_max: Option<f64>) -> String {
        let mut q = format!(
            "SELECT TOP {} source_id, ra, dec, pmra, pmdec, parallax, radial_velocity, phot_g_mean_mag, ref_epoch FROM {} \
             WHERE 1 = CONTAINS(POINT('ICRS', ra, dec), CIRCLE('ICRS', {ra_deg:.8}, {dec_deg:.8}, {radius_deg:.8}))",
            self.max_rows, self.table
        );
        if let Some(g) = g_max {
            q.push_str(&format!(" AND phot_g_mean_mag <= {g:.3}"));
        }
        q.push_str(" ORDER BY phot_g_mean_mag");
        q
    }
}

impl CatalogueSource for TapClient {
    fn name(&self) -> String {
        self.base_url.clone()
    }

    fn cone(
        &self,
        ra_deg: f64,
        dec_deg: f64,
        radius_deg: f64,
        g_max: Option<f64>,
    ) -> Result<Vec<GaiaStar>, CatalogError> {
        check_cone(ra_deg, dec_deg, radius_deg, g_max)?;
        let url = format!("{}/sync", self.base_url);
        let agent = ureq::AgentBuilder::new().timeout_connect(self.timeout).timeout_read(self.timeout).build();
        let query = self.adql(ra_deg, dec_deg, radius_deg, g_max);
        let resp = agent.post(&url).send_form(&[
            ("REQUEST", "doQuery"),
            ("LANG", "ADQL"),
            ("FORMAT", "csv"),
            ("QUERY", &query),
        ]);
        match resp {
            Ok(r) => parse(r.into_reader(), &url),
            Err(ureq::Error::Status(status, r)) => {
                let body: String = r.into_string().unwrap_or_default().chars().take(300).collect();
                Err(CatalogError::Http { url, status, body })
            }
            Err(e) => Err(CatalogError::Network { url, reason: e.to_string() }),
        }
    }
}
