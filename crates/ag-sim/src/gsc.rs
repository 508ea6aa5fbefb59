//! Stars for INDI's CCD simulator. `indi_simulator_ccd` draws its stars from the output of a
//! `gsc` program on PATH (`gsc -c RA DEC -r RADIUS_ARCMIN -m 0 MAG -n N`, the Guide Star
//! Catalog's query tool, which Debian does not ship). [`lines`] answers that query from our sky,
//! one star per line as the simulator's parser reads it (INDI 1.9.9, ccd_simulator.cpp:
//! `sscanf("%10s %f %f %f %f %f %d %d %4s %2s %f %d")`: id, RA and Dec in degrees, position
//! error, magnitude, magnitude error, band, class, plate, origin, distance, direction). The
//! simulator then renders them with its own optics, noise and tracking.

use ag_catalog::GaiaStar;

/// One query, as the simulator asks it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Query {
    /// Centre RA (deg, J2000).
    pub ra_deg: f64,
    /// Centre Dec (deg).
    pub dec_deg: f64,
    /// Radius (arcmin).
    pub radius_arcmin: f64,
    /// Magnitude range.
    pub mag_range: (f64, f64),
    /// At most this many stars (the brightest).
    pub max_stars: usize,
}

/// Why a query cannot be answered.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("gsc query: {0}")]
pub struct QueryError(pub String);

impl Query {
    /// Checked: a sky position, a radius up to 5 deg, a magnitude range.
    pub fn new(
        ra_deg: f64,
        dec_deg: f64,
        radius_arcmin: f64,
        mag_range: (f64, f64),
        max_stars: usize,
    ) -> Result<Query, QueryError> {
        if !(ra_deg.is_finite() && dec_deg.is_finite() && (-90.0..=90.0).contains(&dec_deg)) {
            return Err(QueryError(format!("-c {ra_deg} {dec_deg} is not a sky position")));
        }
        if !(radius_arcmin.is_finite() && radius_arcmin > 0.0 && radius_arcmin <= 300.0) {
            return Err(QueryError(format!("-r {radius_arcmin} arcmin is not in (0, 300]")));
        }
        if !(mag_range.0.is_finite() && mag_range.1.is_finite() && mag_range.0 <= mag_range.1) {
            return Err(QueryError(format!("-m {} {} is not a magnitude range", mag_range.0, mag_range.1)));
        }
        Ok(Query { ra_deg: ra_deg.rem_euclid(360.0), dec_deg, radius_arcmin, mag_range, max_stars })
    }
}

/// The answer: the stars within the query's magnitude range, brightest first, at most
/// `max_stars`, as `gsc` lines. Ids are the star's rank (`W1`, `W2`, ...): the simulator reads at
/// most ten characters of an id, and a Gaia source id has nineteen.
pub fn lines(q: &Query, stars: &[GaiaStar]) -> Vec<String> {
    let mut chosen: Vec<&GaiaStar> =
        stars.iter().filter(|s| s.g_mag.is_finite() && s.g_mag >= q.mag_range.0 && s.g_mag <= q.mag_range.1).collect();
    chosen.sort_by(|a, b| a.g_mag.total_cmp(&b.g_mag));
    chosen.truncate(q.max_stars);
    chosen
        .iter()
        .enumerate()
        .map(|(k, s)| {
            let d = ag_catalog::separation_deg(q.ra_deg, q.dec_deg, s.star.ra_deg, s.star.dec_deg) * 60.0;
            format!(
                "W{:<9} {:11.7} {:+11.7} {:5.1} {:6.2} {:5.2} {} {} {:>4} {:>2} {:8.3} {}",
                k + 1,
                s.star.ra_deg,
                s.star.dec_deg,
                0.2,
                s.g_mag,
                0.05,
                0,
                0,
                "GAIA",
                "GA",
                d,
                0
            )
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn star(ra: f64, dec: f64, g: f64) -> GaiaStar {
        GaiaStar { source_id: 1234567890123456789, star: ag_astrometry::CatalogueStar::fixed(ra, dec), g_mag: g }
    }

    /// The simulator's `sscanf`, field by field: twelve fields, the id at most ten characters,
    /// integers where it reads `%d`, the plate and origin within `%4s` and `%2s`.
    fn scan(line: &str) -> Option<(String, f64, f64, f64)> {
        let f: Vec<&str> = line.split_whitespace().collect();
        if f.len() != 12 || f[0].len() > 10 || f[8].len() > 4 || f[9].len() > 2 {
            return None;
        }
        for i in [6, 7, 11] {
            f[i].parse::<i32>().ok()?;
        }
        for i in [1, 2, 3, 4, 5, 10] {
            f[i].parse::<f32>().ok()?;
        }
        Some((f[0].to_string(), f[1].parse().ok()?, f[2].parse().ok()?, f[4].parse().ok()?))
    }

    #[test]
    fn lines_read_as_the_simulator_reads_them_brightest_first_within_the_range() {
        let q = Query::new(165.0, -35.0, 30.0, (0.0, 15.0), 2).unwrap();
        let stars =
            [star(165.1, -35.05, 14.0), star(164.9, -34.9, 12.5), star(165.0, -35.0, 16.0), star(165.2, -35.1, 9.0)];
        let out = lines(&q, &stars);
        assert_eq!(out.len(), 2, "{out:?}");
        let a = scan(&out[0]).unwrap_or_else(|| panic!("{}", out[0]));
        let b = scan(&out[1]).unwrap();
        assert_eq!((a.0.as_str(), a.3), ("W1", 9.0));
        assert!((a.1 - 165.2).abs() < 1e-6 && (a.2 + 35.1).abs() < 1e-6, "{a:?}");
        assert_eq!((b.0.as_str(), b.3), ("W2", 12.5));
    }

    #[test]
    fn absurd_queries_are_named() {
        assert!(Query::new(10.0, 95.0, 10.0, (0.0, 17.0), 10).unwrap_err().0.contains("sky position"));
        assert!(Query::new(10.0, 5.0, -1.0, (0.0, 17.0), 10).unwrap_err().0.contains("-r -1"));
        assert!(Query::new(10.0, 5.0, 1.0, (17.0, 0.0), 10).unwrap_err().0.contains("-m 17 0"));
        assert!(Query::new(f64::NAN, 5.0, 1.0, (0.0, 17.0), 10).is_err());
        assert_eq!(Query::new(-10.0, 5.0, 1.0, (0.0, 17.0), 10).unwrap().ra_deg, 350.0);
    }
}
