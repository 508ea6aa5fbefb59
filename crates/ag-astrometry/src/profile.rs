//! The instrument profile: every instrument constant, from one TOML file.
//!
//! The embedded default is `profiles/weave.toml` at the top of the repository. This crate reads
//! only the tables it needs (`site`, `optics`, `lifu`, `mos`); other parts of weave-ag read their
//! own tables from the same file. Parsing is done from a string: reading files is the caller's
//! business.

use serde::Deserialize;

use crate::detector::{FibreMapping, LifuDetector, PixelXY};
use crate::error::AstrometryError;
use crate::observer::Site;
use crate::optics::{Optics, PlateGeometry, PlateXY};
use crate::{ARCSEC_PER_RAD, RAD_PER_DEG};

/// The WEAVE profile, as embedded in the binary.
pub const WEAVE_PROFILE_TOML: &str = include_str!("../../../profiles/weave.toml");

#[derive(Debug, Deserialize)]
struct RawProfile {
    name: String,
    site: RawSite,
    optics: RawOptics,
    lifu: RawLifu,
    mos: RawMos,
}

#[derive(Debug, Deserialize)]
struct RawSite {
    longitude_deg: f64,
    latitude_deg: f64,
    height_m: f64,
}

#[derive(Debug, Deserialize)]
struct RawOptics {
    focal_plane_scale_um_per_arcsec: f64,
    distortion_d2: f64,
    distortion_d4: f64,
    wavelength_um: f64,
}

#[derive(Debug, Deserialize)]
struct RawLifu {
    r0_deg: f64,
    axis_plate_mm: [f64; 2],
    central_fibre_plate_mm: [f64; 2],
    detector: RawLifuDetector,
}

#[derive(Debug, Deserialize)]
struct RawLifuDetector {
    nx: usize,
    ny: usize,
    pixel_size_um: f64,
    pixel_scale_arcsec: f64,
    centre_plate_mm: [f64; 2],
    centre_px: [f64; 2],
    orientation_deg: f64,
    flip_x: bool,
    #[serde(default)]
    overscan_columns: Vec<[usize; 2]>,
}

#[derive(Debug, Deserialize)]
struct RawMos {
    r0_deg: f64,
    axis_plate_mm: [f64; 2],
    fibre_core_um: f64,
    relay_magnification: f64,
    flip_x: bool,
    detector: RawMosDetector,
    #[serde(default)]
    fibres: Vec<MosFibreDefault>,
}

#[derive(Debug, Deserialize)]
struct RawMosDetector {
    nx: usize,
    ny: usize,
    pixel_size_um: f64,
}

/// Focal-plane optics constants.
#[derive(Debug, Clone, PartialEq)]
pub struct OpticsProfile {
    /// Focal-plane scale (um per arcsec).
    pub focal_plane_scale_um_per_arcsec: f64,
    /// Distortion coefficients of F(rho) = 1 + d2 rho^2 + d4 rho^4.
    pub distortion_d2: f64,
    /// See `distortion_d2`.
    pub distortion_d4: f64,
    /// Effective wavelength of the AG passband (um).
    pub wavelength_um: f64,
}

impl OpticsProfile {
    /// Focal length (mm) from the focal-plane scale.
    pub fn focal_length_mm(&self) -> f64 {
        self.focal_plane_scale_um_per_arcsec * 1e-3 * ARCSEC_PER_RAD
    }

    /// The optics model.
    pub fn optics(&self) -> Optics {
        Optics { focal_length_mm: self.focal_length_mm(), d2: self.distortion_d2, d4: self.distortion_d4 }
    }
}

/// LIFU constants.
#[derive(Debug, Clone, PartialEq)]
pub struct LifuProfile {
    /// Rotation offset r0 (degrees).
    pub r0_deg: f64,
    /// Plate position of the optical axis (x0, y0).
    pub axis_plate: PlateXY,
    /// Plate position of the central LIFU fibre.
    pub central_fibre_plate: PlateXY,
    /// The AG detector.
    pub detector: LifuDetector,
    /// Nominal pixel scale (arcsec/px), checked against pixel size and focal-plane scale.
    pub pixel_scale_arcsec: f64,
    /// Overscan column ranges [start, end).
    pub overscan_columns: Vec<[usize; 2]>,
}

impl LifuProfile {
    /// Plate geometry of the LIFU unit.
    pub fn plate_geometry(&self, optics: &OpticsProfile) -> PlateGeometry {
        plate_geometry(optics, self.r0_deg, self.axis_plate)
    }
}

/// One guide fibre's default calibration on the MOS AG CCD.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
pub struct MosFibreDefault {
    /// Fibre number (1-8).
    pub id: u32,
    /// Fibre centre on the CCD (px).
    pub ccd_x_px: f64,
    /// Fibre centre on the CCD (px).
    pub ccd_y_px: f64,
    /// Orientation of the fibre image on the CCD (degrees).
    pub orientation_deg: f64,
}

/// MOS constants.
#[derive(Debug, Clone, PartialEq)]
pub struct MosProfile {
    /// Rotation offset r0 (degrees).
    pub r0_deg: f64,
    /// Plate position of the optical axis (x0, y0).
    pub axis_plate: PlateXY,
    /// Guide-fibre core diameter (um).
    pub fibre_core_um: f64,
    /// Relay magnification (fibre face to CCD).
    pub relay_magnification: f64,
    /// Whether the relay mirrors the fibre images in x.
    pub flip_x: bool,
    /// CCD columns.
    pub nx: usize,
    /// CCD rows.
    pub ny: usize,
    /// CCD pixel size (um).
    pub pixel_size_um: f64,
    /// Default calibration of the fibres on the CCD.
    pub fibres: Vec<MosFibreDefault>,
}

impl MosProfile {
    /// Plate geometry of a MOS field plate.
    pub fn plate_geometry(&self, optics: &OpticsProfile) -> PlateGeometry {
        plate_geometry(optics, self.r0_deg, self.axis_plate)
    }

    /// CCD pixels per mm of plate.
    pub fn px_per_mm(&self) -> f64 {
        self.relay_magnification * 1000.0 / self.pixel_size_um
    }

    /// Fibre core diameter on the CCD (px).
    pub fn fibre_diameter_px(&self) -> f64 {
        self.fibre_core_um / 1000.0 * self.px_per_mm()
    }

    /// The mapping of a fibre whose plate end is at `plate_centre` (rotation `plate_rotation_deg`),
    /// calibrated at `ccd_centre` with `orientation_deg`.
    pub fn fibre_mapping(
        &self,
        plate_centre: PlateXY,
        plate_rotation_deg: f64,
        ccd_centre: PixelXY,
        orientation_deg: f64,
    ) -> FibreMapping {
        FibreMapping::new(
            plate_centre,
            plate_rotation_deg * RAD_PER_DEG,
            ccd_centre,
            orientation_deg * RAD_PER_DEG,
            self.flip_x,
            self.px_per_mm(),
        )
    }
}

/// All instrument constants.
#[derive(Debug, Clone, PartialEq)]
pub struct InstrumentProfile {
    /// Profile name (written to FITS headers as AGPROF).
    pub name: String,
    /// Site longitude (deg E), geodetic latitude (deg), height (m).
    pub site_deg: [f64; 3],
    /// Optics.
    pub optics: OpticsProfile,
    /// LIFU unit.
    pub lifu: LifuProfile,
    /// MOS plates.
    pub mos: MosProfile,
}

fn plate_geometry(optics: &OpticsProfile, r0_deg: f64, axis: PlateXY) -> PlateGeometry {
    PlateGeometry { optics: optics.optics(), r0_rad: r0_deg * RAD_PER_DEG, x0_mm: axis.x_mm, y0_mm: axis.y_mm }
}

fn profile_err(msg: impl Into<String>) -> AstrometryError {
    AstrometryError::Profile(msg.into())
}

/// `v` within a physical range [lo, hi] (the profile's field named when not).
fn within(name: &str, v: f64, lo: f64, hi: f64, unit: &str) -> Result<f64, AstrometryError> {
    if v.is_finite() && (lo..=hi).contains(&v) {
        Ok(v)
    } else {
        Err(profile_err(format!("{name} = {v} is outside the physical range {lo}..{hi} {unit}")))
    }
}

/// A detector size within 16..16384 px a side.
fn detector_size(name: &str, nx: usize, ny: usize) -> Result<(), AstrometryError> {
    for (axis, n) in [("nx", nx), ("ny", ny)] {
        if !(16..=16384).contains(&n) {
            return Err(profile_err(format!("{name}.{axis} = {n} is outside 16..16384 px")));
        }
    }
    Ok(())
}

fn finite(name: &str, v: f64) -> Result<f64, AstrometryError> {
    if v.is_finite() {
        Ok(v)
    } else {
        Err(profile_err(format!("{name} must be finite, got {v}")))
    }
}

impl InstrumentProfile {
    /// The embedded WEAVE profile.
    pub fn weave() -> Self {
        // The embedded file is parsed and validated by a unit test, so this cannot fail in a
        // released binary.
        Self::from_toml_str(WEAVE_PROFILE_TOML)
            .unwrap_or_else(|e| unreachable!("embedded WEAVE profile is invalid: {e}"))
    }

    /// Parse and validate a profile.
    pub fn from_toml_str(text: &str) -> Result<Self, AstrometryError> {
        let raw: RawProfile = toml::from_str(text).map_err(|e| profile_err(e.to_string()))?;
        let o = &raw.optics;
        // Ranges: wide enough for any telescope an AG of this kind serves, narrow enough that a
        // typing error (a missing decimal point, a value in the wrong unit) is caught.
        within("optics.focal_plane_scale_um_per_arcsec", o.focal_plane_scale_um_per_arcsec, 1.0, 1000.0, "um/arcsec")?;
        within("optics.distortion_d2", o.distortion_d2, -1e4, 1e4, "")?;
        within("optics.distortion_d4", o.distortion_d4, -1e8, 1e8, "")?;
        within("optics.wavelength_um", o.wavelength_um, 0.3, 2.5, "um")?;
        let optics = OpticsProfile {
            focal_plane_scale_um_per_arcsec: o.focal_plane_scale_um_per_arcsec,
            distortion_d2: o.distortion_d2,
            distortion_d4: o.distortion_d4,
            wavelength_um: o.wavelength_um,
        };
        // The radial mapping must stay monotonic over the 2 deg field (F invertible).
        let rho = 1.2 * RAD_PER_DEG;
        let slope = 1.0 + rho * rho * (3.0 * o.distortion_d2 + 5.0 * o.distortion_d4 * rho * rho);
        if slope <= 0.0 {
            return Err(profile_err(
                "optics distortion makes the radial mapping non-monotonic within 1.2 deg of the axis",
            ));
        }

        let d = &raw.lifu.detector;
        within("lifu.detector.pixel_size_um", d.pixel_size_um, 1.0, 100.0, "um")?;
        within("lifu.detector.pixel_scale_arcsec", d.pixel_scale_arcsec, 0.01, 10.0, "arcsec")?;
        detector_size("lifu.detector", d.nx, d.ny)?;
        let derived = d.pixel_size_um / o.focal_plane_scale_um_per_arcsec;
        if (derived / d.pixel_scale_arcsec - 1.0).abs() > 0.01 {
            return Err(profile_err(format!(
                "lifu.detector.pixel_scale_arcsec = {} disagrees with pixel_size_um / focal_plane_scale = {derived:.4} by more than 1 %",
                d.pixel_scale_arcsec
            )));
        }
        for (i, r) in d.overscan_columns.iter().enumerate() {
            if r[0] >= r[1] || r[1] > d.nx {
                return Err(profile_err(format!(
                    "lifu.detector.overscan_columns[{i}] = {r:?} is not a range within 0..{}",
                    d.nx
                )));
            }
        }
        for (name, v) in [
            ("lifu.r0_deg", raw.lifu.r0_deg),
            ("lifu.axis_plate_mm", raw.lifu.axis_plate_mm[0] + raw.lifu.axis_plate_mm[1]),
            ("lifu.detector.centre_plate_mm", d.centre_plate_mm[0] + d.centre_plate_mm[1]),
            ("lifu.detector.centre_px", d.centre_px[0] + d.centre_px[1]),
            ("lifu.detector.orientation_deg", d.orientation_deg),
            ("mos.r0_deg", raw.mos.r0_deg),
            ("mos.axis_plate_mm", raw.mos.axis_plate_mm[0] + raw.mos.axis_plate_mm[1]),
        ] {
            finite(name, v)?;
        }
        let detector = LifuDetector::new(
            d.nx,
            d.ny,
            d.pixel_size_um / 1000.0,
            PlateXY { x_mm: d.centre_plate_mm[0], y_mm: d.centre_plate_mm[1] },
            PixelXY { x: d.centre_px[0], y: d.centre_px[1] },
            d.orientation_deg * RAD_PER_DEG,
            d.flip_x,
        );
        let lifu = LifuProfile {
            r0_deg: raw.lifu.r0_deg,
            axis_plate: PlateXY { x_mm: raw.lifu.axis_plate_mm[0], y_mm: raw.lifu.axis_plate_mm[1] },
            central_fibre_plate: PlateXY {
                x_mm: raw.lifu.central_fibre_plate_mm[0],
                y_mm: raw.lifu.central_fibre_plate_mm[1],
            },
            detector,
            pixel_scale_arcsec: d.pixel_scale_arcsec,
            overscan_columns: d.overscan_columns.clone(),
        };

        let m = &raw.mos;
        within("mos.fibre_core_um", m.fibre_core_um, 10.0, 2000.0, "um")?;
        within("mos.relay_magnification", m.relay_magnification, 0.05, 20.0, "")?;
        within("mos.detector.pixel_size_um", m.detector.pixel_size_um, 1.0, 100.0, "um")?;
        detector_size("mos.detector", m.detector.nx, m.detector.ny)?;
        if m.fibres.is_empty() {
            return Err(profile_err("mos.fibres: no guide fibres (1 to 16 expected)"));
        }
        if m.fibres.len() > 16 {
            return Err(profile_err(format!("mos.fibres: {} guide fibres (1 to 16 expected)", m.fibres.len())));
        }
        for (k, f) in m.fibres.iter().enumerate() {
            if m.fibres[..k].iter().any(|g| g.id == f.id) {
                return Err(profile_err(format!("mos.fibres: fibre id {} appears twice", f.id)));
            }
            let name = |n: &str| format!("mos.fibres[id={}].{n}", f.id);
            within(&name("ccd_x_px"), f.ccd_x_px, 0.0, m.detector.nx as f64 - 1.0, "px (on the CCD)")?;
            within(&name("ccd_y_px"), f.ccd_y_px, 0.0, m.detector.ny as f64 - 1.0, "px (on the CCD)")?;
            within(&name("orientation_deg"), f.orientation_deg, -360.0, 360.0, "deg")?;
        }
        let mos = MosProfile {
            r0_deg: m.r0_deg,
            axis_plate: PlateXY { x_mm: m.axis_plate_mm[0], y_mm: m.axis_plate_mm[1] },
            fibre_core_um: m.fibre_core_um,
            relay_magnification: m.relay_magnification,
            flip_x: m.flip_x,
            nx: m.detector.nx,
            ny: m.detector.ny,
            pixel_size_um: m.detector.pixel_size_um,
            fibres: m.fibres.clone(),
        };
        let site = Site::from_degrees(raw.site.longitude_deg, raw.site.latitude_deg, raw.site.height_m);
        site.validate().map_err(|e| profile_err(format!("site: {e}")))?;
        Ok(InstrumentProfile {
            name: raw.name,
            site_deg: [raw.site.longitude_deg, raw.site.latitude_deg, raw.site.height_m],
            optics,
            lifu,
            mos,
        })
    }

    /// The observatory site.
    pub fn site(&self) -> Site {
        Site::from_degrees(self.site_deg[0], self.site_deg[1], self.site_deg[2])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn embedded_weave_profile_parses_and_matches_the_paper() {
        let p = InstrumentProfile::from_toml_str(WEAVE_PROFILE_TOML).unwrap();
        assert_eq!(p.name, "WEAVE");
        // 56.7 um/arcsec -> f = 11695.2 mm.
        assert!((p.optics.focal_length_mm() - 11695.21).abs() < 0.01, "{}", p.optics.focal_length_mm());
        assert_eq!((p.lifu.detector.nx, p.lifu.detector.ny), (1072, 977));
        // 94 mm between AG centre and central LIFU fibre.
        assert!((p.lifu.central_fibre_plate.y_mm - p.lifu.detector.centre_plate.y_mm - 94.0).abs() < 1e-12);
        // 270 um fibre -> about 21 px on the MOS CCD.
        assert!((p.mos.fibre_diameter_px() - 20.77).abs() < 0.01);
        assert_eq!(p.mos.fibres.len(), 8);
    }

    #[test]
    fn inconsistent_pixel_scale_is_refused_by_name() {
        let bad = WEAVE_PROFILE_TOML.replace("pixel_scale_arcsec = 0.229", "pixel_scale_arcsec = 0.3");
        let e = InstrumentProfile::from_toml_str(&bad).unwrap_err().to_string();
        assert!(e.contains("pixel_scale_arcsec"), "{e}");
    }

    #[test]
    fn missing_key_is_refused_by_name() {
        let bad = WEAVE_PROFILE_TOML.replace("distortion_d4 = 0.0", "");
        let e = InstrumentProfile::from_toml_str(&bad).unwrap_err().to_string();
        assert!(e.contains("distortion_d4"), "{e}");
    }

    #[test]
    fn absurd_profiles_are_refused_by_field() {
        let text = include_str!("../../../profiles/weave.toml");
        let refused = |from: &str, to: &str, field: &str| {
            assert!(text.contains(from), "{from}");
            let e = InstrumentProfile::from_toml_str(&text.replacen(from, to, 1)).unwrap_err().to_string();
            assert!(e.contains(field), "{to}: {e}");
        };
        // The reproducers of issue 18: a 2e9 x 2e9 detector, distortion 1e300, a fibre at
        // ccd_x 1e12, a 1e9 um fibre core, duplicate fibre ids.
        refused("nx = 1072", "nx = 2000000000", "lifu.detector.nx");
        refused("distortion_d2 = 15.0", "distortion_d2 = 1e300", "optics.distortion_d2");
        refused("fibre_core_um = 270.0", "fibre_core_um = 1e9", "mos.fibre_core_um");
        refused("pixel_size_um = 13.0", "pixel_size_um = 13000.0", "lifu.detector.pixel_size_um");
        let first_x = text.find("ccd_x_px").unwrap();
        let line_end = first_x + text[first_x..].find('\n').unwrap();
        let mutated = format!("{}ccd_x_px = 1e12{}", &text[..first_x], &text[line_end..]);
        let e = InstrumentProfile::from_toml_str(&mutated).unwrap_err().to_string();
        assert!(e.contains("ccd_x_px"), "{e}");
        let second_id = text.match_indices("id = ").nth(1).unwrap().0;
        let id_end = second_id + text[second_id..].find('\n').unwrap();
        let first_id_line = &text[text.match_indices("id = ").next().unwrap().0..];
        let first_id_line = &first_id_line[..first_id_line.find('\n').unwrap()];
        let dup = format!("{}{}{}", &text[..second_id], first_id_line, &text[id_end..]);
        let e = InstrumentProfile::from_toml_str(&dup).unwrap_err().to_string();
        assert!(e.contains("appears twice"), "{e}");
        // And the embedded profile itself passes.
        assert!(InstrumentProfile::from_toml_str(text).is_ok());
    }
}
