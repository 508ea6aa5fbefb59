//! Time: UTC with leap seconds, TT and UT1, exactly as SOFA handles them.
//!
//! UTC is held as SOFA's two-part "quasi Julian Date" (`iauDtf2d` convention: a UTC day is one JD
//! day whether it lasts 86399, 86400 or 86401 SI seconds), so leap seconds are represented
//! without ambiguity. The leap-second table is SOFA's (`iauDat`, via `sofars`).

use crate::error::AstrometryError;

/// A UTC instant as a two-part quasi Julian Date.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct UtcTime {
    jd1: f64,
    jd2: f64,
}

/// A TT instant as a two-part Julian Date (also used, to well under a microsecond of
/// significance for astrometry, wherever SOFA asks for TDB).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TtEpoch {
    /// First part (usually the day).
    pub jd1: f64,
    /// Second part (usually the fraction).
    pub jd2: f64,
}

impl TtEpoch {
    /// The Julian Date as one number (loses precision; for display and interval arithmetic).
    pub fn jd(&self) -> f64 {
        self.jd1 + self.jd2
    }

    /// Julian years from `other` to `self`.
    pub fn years_since(&self, other: &TtEpoch) -> f64 {
        ((self.jd1 - other.jd1) + (self.jd2 - other.jd2)) / 365.25
    }

    /// This epoch as a Julian epoch (e.g. 2016.0).
    pub fn julian_year(&self) -> f64 {
        2000.0 + ((self.jd1 - 2451545.0) + self.jd2) / 365.25
    }

    /// The TT epoch of a Julian epoch such as Gaia's `ref_epoch` (2016.0).
    pub fn from_julian_year(year: f64) -> TtEpoch {
        let (a, b) = sofars::cal::epj2jd(year);
        TtEpoch { jd1: a, jd2: b }
    }
}

impl UtcTime {
    /// From calendar fields (seconds may reach 60.999... inside a leap second).
    pub fn from_calendar(
        year: i32,
        month: i32,
        day: i32,
        hour: i32,
        minute: i32,
        second: f64,
    ) -> Result<Self, AstrometryError> {
        let text = format!("{year:04}-{month:02}-{day:02}T{hour:02}:{minute:02}:{second}");
        if !second.is_finite() {
            return Err(AstrometryError::InvalidTime { text, reason: "seconds are not a finite number".into() });
        }
        if second >= 60.0 {
            // SOFA accepts 60.x on any day with a warning (and means the next day); here it is
            // valid only inside a real leap second.
            let leap = leap_seconds_at_end_of_day(year, month, day).unwrap_or(0.0);
            if second >= 60.0 + leap {
                return Err(AstrometryError::InvalidTime {
                    text,
                    reason: "second out of range (60.x is accepted only inside a leap second)".into(),
                });
            }
        }
        match sofars::ts::dtf2d("UTC", year, month, day, hour, minute, second) {
            Ok((jd1, jd2)) => Ok(UtcTime { jd1, jd2 }),
            Err(status) => Err(AstrometryError::InvalidTime {
                text,
                reason: match status {
                    -1 => "year out of range".into(),
                    -2 => "month out of range".into(),
                    -3 => "day out of range".into(),
                    -4 => "hour out of range".into(),
                    -5 => "minute out of range".into(),
                    -6 => "second out of range (60.x is accepted only inside a leap second)".into(),
                    s => format!("SOFA dtf2d status {s}"),
                },
            }),
        }
    }

    /// Parse ISO 8601 UTC: `YYYY-MM-DDTHH:MM:SS[.fff...][Z]` (a space may replace the `T`).
    pub fn parse_iso(text: &str) -> Result<Self, AstrometryError> {
        let bad = |reason: &str| AstrometryError::InvalidTime { text: text.to_string(), reason: reason.to_string() };
        let s = text.trim();
        let s = s.strip_suffix('Z').or_else(|| s.strip_suffix('z')).unwrap_or(s);
        let (date, clock) =
            s.split_once(['T', 't', ' ']).ok_or_else(|| bad("expected YYYY-MM-DDTHH:MM:SS[.fff][Z]"))?;
        let mut d = date.split('-');
        let (y, mo, da) = match (d.next(), d.next(), d.next(), d.next()) {
            (Some(y), Some(m), Some(dd), None) if y.len() == 4 && m.len() == 2 && dd.len() == 2 => (y, m, dd),
            _ => return Err(bad("date must be YYYY-MM-DD")),
        };
        let mut c = clock.split(':');
        let (h, mi, se) = match (c.next(), c.next(), c.next(), c.next()) {
            (Some(h), Some(m), Some(sec), None) if h.len() == 2 && m.len() == 2 && sec.len() >= 2 => (h, m, sec),
            _ => return Err(bad("time must be HH:MM:SS[.fff]")),
        };
        let int = |f: &str, what: &str| -> Result<i32, AstrometryError> {
            if !f.bytes().all(|b| b.is_ascii_digit()) {
                return Err(bad(&format!("{what} is not a number")));
            }
            f.parse::<i32>().map_err(|_| bad(&format!("{what} is not a number")))
        };
        let second_ok = se.bytes().all(|b| b.is_ascii_digit() || b == b'.')
            && se.as_bytes()[0].is_ascii_digit()
            && se.as_bytes()[1].is_ascii_digit()
            && (se.len() == 2 || se.as_bytes()[2] == b'.');
        if !second_ok {
            return Err(bad("seconds must be SS[.fff]"));
        }
        let sec: f64 = se.parse().map_err(|_| bad("seconds are not a number"))?;
        let t = UtcTime::from_calendar(
            int(y, "year")?,
            int(mo, "month")?,
            int(da, "day")?,
            int(h, "hour")?,
            int(mi, "minute")?,
            sec,
        )
        .map_err(|e| match e {
            AstrometryError::InvalidTime { reason, .. } => bad(&reason),
            other => other,
        })?;
        Ok(t)
    }

    /// The two-part quasi Julian Date, as SOFA takes it.
    pub fn jd(&self) -> (f64, f64) {
        (self.jd1, self.jd2)
    }

    /// Build directly from a two-part quasi JD (as returned by [`UtcTime::jd`]).
    pub fn from_jd(jd1: f64, jd2: f64) -> Self {
        UtcTime { jd1, jd2 }
    }

    /// Terrestrial Time.
    pub fn tt(&self) -> Result<TtEpoch, AstrometryError> {
        let bad = |s: i32| AstrometryError::InvalidTime {
            text: format!("JD {}", self.jd1 + self.jd2),
            reason: format!("UTC to TT failed (SOFA status {s})"),
        };
        let (tai1, tai2) = sofars::ts::utctai(self.jd1, self.jd2).map_err(bad)?;
        let (tt1, tt2) = sofars::ts::taitt(tai1, tai2).map_err(bad)?;
        Ok(TtEpoch { jd1: tt1, jd2: tt2 })
    }

    /// UT1, given UT1-UTC in seconds.
    pub fn ut1(&self, dut1_s: f64) -> Result<(f64, f64), AstrometryError> {
        sofars::ts::utcut1(self.jd1, self.jd2, dut1_s).map_err(|s| AstrometryError::InvalidTime {
            text: format!("JD {}", self.jd1 + self.jd2),
            reason: format!("UTC to UT1 failed (SOFA status {s})"),
        })
    }

    /// This instant plus `seconds` of elapsed time (through TAI, so leap seconds are counted).
    pub fn plus_seconds(&self, seconds: f64) -> Result<UtcTime, AstrometryError> {
        let bad = |s: i32| AstrometryError::InvalidTime {
            text: format!("JD {}", self.jd1 + self.jd2),
            reason: format!("time arithmetic failed (SOFA status {s})"),
        };
        let (tai1, tai2) = sofars::ts::utctai(self.jd1, self.jd2).map_err(bad)?;
        let (u1, u2) = sofars::ts::taiutc(tai1, tai2 + seconds / 86400.0).map_err(bad)?;
        Ok(UtcTime { jd1: u1, jd2: u2 })
    }

    /// SI seconds from `earlier` to `self` (negative if `self` is earlier), through TT so that
    /// leap seconds count. The one way the project measures an interval between two instants.
    pub fn seconds_since(&self, earlier: &UtcTime) -> Result<f64, AstrometryError> {
        Ok(self.tt()?.years_since(&earlier.tt()?) * 365.25 * 86400.0)
    }

    /// ISO 8601 text with millisecond precision and a trailing Z.
    pub fn to_iso(&self) -> String {
        match sofars::ts::d2dtf("UTC", 3, self.jd1, self.jd2) {
            Ok((y, m, d, hmsf)) => {
                format!("{y:04}-{m:02}-{d:02}T{:02}:{:02}:{:02}.{:03}Z", hmsf[0], hmsf[1], hmsf[2], hmsf[3])
            }
            Err(_) => format!("JD{}", self.jd1 + self.jd2),
        }
    }
}

/// Seconds added (or removed) at the end of a UTC day: 1 on a leap-second day, else 0.
fn leap_seconds_at_end_of_day(year: i32, month: i32, day: i32) -> Option<f64> {
    let (d1, d2) = sofars::cal::cal2jd(year, month, day).ok()?;
    let (ny, nm, nd, _) = sofars::cal::jd2cal(d1, d2 + 1.5).ok()?;
    let today = sofars::ts::dat(year, month, day, 0.5).ok()?;
    let tomorrow = sofars::ts::dat(ny, nm, nd, 0.0).ok()?;
    Some(tomorrow - today)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_iso_with_and_without_z() {
        let a = UtcTime::parse_iso("2024-03-05T22:13:45.125Z").unwrap();
        let b = UtcTime::parse_iso("2024-03-05 22:13:45.125").unwrap();
        assert_eq!(a, b);
        assert_eq!(a.to_iso(), "2024-03-05T22:13:45.125Z");
    }

    #[test]
    fn leap_second_is_a_valid_instant_and_counts_as_a_second() {
        // 2016-12-31T23:59:60 was the last leap second (TAI-UTC went from 36 s to 37 s).
        let leap = UtcTime::parse_iso("2016-12-31T23:59:60.5").unwrap();
        let before = UtcTime::parse_iso("2016-12-31T23:59:59.5").unwrap();
        let after = UtcTime::parse_iso("2017-01-01T00:00:00.5").unwrap();
        let dt_leap = leap.tt().unwrap().years_since(&before.tt().unwrap()) * 365.25 * 86400.0;
        let dt_after = after.tt().unwrap().years_since(&before.tt().unwrap()) * 365.25 * 86400.0;
        assert!((dt_leap - 1.0).abs() < 1e-5, "{dt_leap}");
        assert!((dt_after - 2.0).abs() < 1e-5, "{dt_after}");
        // And 23:59:60 on a day without a leap second is refused.
        assert!(UtcTime::parse_iso("2018-12-31T23:59:60.5").is_err());
    }

    #[test]
    fn tt_minus_utc_is_69_184_s_after_2017() {
        let t = UtcTime::parse_iso("2025-01-01T00:00:00").unwrap();
        let (u1, u2) = t.jd();
        let tt = t.tt().unwrap();
        let d = ((tt.jd1 - u1) + (tt.jd2 - u2)) * 86400.0;
        assert!((d - 69.184).abs() < 1e-6, "{d}");
    }

    #[test]
    fn malformed_times_are_refused_with_a_reason() {
        for bad in [
            "",
            "2024-03-05",
            "2024-3-5T01:02:03",
            "2024-03-05T25:00:00",
            "2024-02-30T00:00:00",
            "2024-03-05T01:02:0x",
            "2024-03-05T01:02:03.5.6",
            "nan",
        ] {
            let e = UtcTime::parse_iso(bad).unwrap_err();
            assert!(e.to_string().contains("invalid UTC time"), "{bad}: {e}");
        }
    }

    #[test]
    fn plus_seconds_crosses_midnight() {
        let t = UtcTime::parse_iso("2025-07-07T23:59:30").unwrap();
        assert_eq!(t.plus_seconds(45.0).unwrap().to_iso(), "2025-07-08T00:00:15.000Z");
    }
}
