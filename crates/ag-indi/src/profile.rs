//! A generic imaging-guider profile for an INDI camera on an INDI mount: the AG's LIFU path
//! with the camera on the optical axis, its plate scale from the focal length (SCOPE_INFO) and
//! pixel size (CCD_INFO), no distortion, the target at a chosen pixel. The detector's
//! orientation and parity are what the first frame's solution says (see the tests); the MOS
//! tables are the embedded WEAVE profile's, unused.

use ag_astrometry::{AstrometryError, InstrumentProfile, WEAVE_PROFILE_TOML};

/// An imaging set-up.
#[derive(Debug, Clone, PartialEq)]
pub struct ImagingSetup {
    /// The profile's name (AGPROF in the frames).
    pub name: String,
    /// Site longitude (deg E), latitude (deg), height (m).
    pub site_deg: [f64; 3],
    /// Focal length (mm).
    pub focal_length_mm: f64,
    /// Pixel size (um).
    pub pixel_um: f64,
    /// Columns and rows.
    pub nx: usize,
    /// See `nx`.
    pub ny: usize,
    /// Detector rotation against the plate axes (deg, counter-clockwise).
    pub orientation_deg: f64,
    /// Mirrored in x.
    pub flip_x: bool,
    /// Where the target is to be brought (px).
    pub target_px: (f64, f64),
}

impl ImagingSetup {
    /// Plate scale (arcsec per pixel).
    pub fn scale_arcsec(&self) -> f64 {
        self.pixel_um / self.um_per_arcsec()
    }

    fn um_per_arcsec(&self) -> f64 {
        self.focal_length_mm * 1000.0 / ag_astrometry::ARCSEC_PER_RAD
    }

    /// The profile as TOML.
    pub fn to_toml(&self) -> String {
        let mos = WEAVE_PROFILE_TOML.find("[mos]").map_or("", |i| &WEAVE_PROFILE_TOML[i..]);
        let centre = ((self.nx as f64 - 1.0) / 2.0, (self.ny as f64 - 1.0) / 2.0);
        // The target's plate position, by the detector's own inverse mapping.
        let detector = ag_astrometry::LifuDetector::new(
            self.nx,
            self.ny,
            self.pixel_um / 1000.0,
            ag_astrometry::PlateXY { x_mm: 0.0, y_mm: 0.0 },
            ag_astrometry::PixelXY { x: centre.0, y: centre.1 },
            self.orientation_deg.to_radians(),
            self.flip_x,
        );
        let t = detector.plate(ag_astrometry::PixelXY { x: self.target_px.0, y: self.target_px.1 });
        let (px, py) = (t.x_mm, t.y_mm);
        format!(
            "# A generic imaging guider on INDI devices (weave-ag ag-indi::profile).\n\
             name = {name:?}\n\n[site]\nlongitude_deg = {lon}\nlatitude_deg = {lat}\nheight_m = {h}\n\n\
             [optics]\nfocal_plane_scale_um_per_arcsec = {fps}\ndistortion_d2 = 0.0\ndistortion_d4 = 0.0\nwavelength_um = 0.65\n\n\
             [lifu]\nr0_deg = 0.0\naxis_plate_mm = [0.0, 0.0]\ncentral_fibre_plate_mm = [{px}, {py}]\n\n\
             [lifu.detector]\nnx = {nx}\nny = {ny}\npixel_size_um = {pix}\npixel_scale_arcsec = {scale}\n\
             centre_plate_mm = [0.0, 0.0]\ncentre_px = [{cx}, {cy}]\norientation_deg = {ori}\nflip_x = {flip}\noverscan_columns = []\n\n{mos}",
            name = self.name,
            lon = self.site_deg[0],
            lat = self.site_deg[1],
            h = self.site_deg[2],
            fps = self.um_per_arcsec(),
            nx = self.nx,
            ny = self.ny,
            pix = self.pixel_um,
            scale = self.scale_arcsec(),
            cx = centre.0,
            cy = centre.1,
            ori = self.orientation_deg,
            flip = self.flip_x,
        )
    }

    /// The eight set-ups a camera of unknown orientation may be in: this one turned by 0, 90,
    /// 180 and 270 deg, unmirrored and mirrored (a first frame tells which; see
    /// `ag_guide::lifu::best_orientation`).
    pub fn orientations(&self) -> Vec<ImagingSetup> {
        [false, true]
            .iter()
            .flat_map(|&flip| {
                (0..4).map(move |k| ImagingSetup {
                    orientation_deg: (self.orientation_deg + 90.0 * k as f64) % 360.0,
                    flip_x: flip ^ self.flip_x,
                    ..self.clone()
                })
            })
            .collect()
    }

    /// The profile, validated as any profile file is.
    pub fn profile(&self) -> Result<InstrumentProfile, AstrometryError> {
        InstrumentProfile::from_toml_str(&self.to_toml())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn setup() -> ImagingSetup {
        ImagingSetup {
            name: "INDI CCD Simulator".into(),
            site_deg: [-17.88, 28.76, 2344.0],
            focal_length_mm: 1000.0,
            pixel_um: 5.2,
            nx: 1280,
            ny: 1024,
            orientation_deg: 90.0,
            flip_x: false,
            target_px: (639.5, 511.5),
        }
    }

    #[test]
    fn the_profile_validates_with_the_scale_of_its_optics_and_its_target_on_the_chosen_pixel() {
        let p = setup().profile().expect("a valid profile");
        assert_eq!(p.name, "INDI CCD Simulator");
        assert!((p.lifu.pixel_scale_arcsec - 1.0726).abs() < 1e-3, "{}", p.lifu.pixel_scale_arcsec);
        assert_eq!((p.lifu.detector.nx, p.lifu.detector.ny), (1280, 1024));
        // The target pixel maps back from its plate position, for any orientation and parity.
        for (ori, flip, target) in
            [(0.0, false, (100.0, 900.0)), (90.0, false, (1000.0, 20.0)), (33.0, true, (5.0, 600.0))]
        {
            let s = ImagingSetup { orientation_deg: ori, flip_x: flip, target_px: target, ..setup() };
            let p = s.profile().unwrap();
            let px = p.lifu.detector.pixel(p.lifu.central_fibre_plate);
            assert!((px.x - target.0).abs() < 1e-9 && (px.y - target.1).abs() < 1e-9, "{ori} {flip}: {px:?}");
        }
    }

    #[test]
    fn the_eight_orientations_are_distinct() {
        let all = setup().orientations();
        assert_eq!(all.len(), 8);
        for (i, a) in all.iter().enumerate() {
            for b in &all[i + 1..] {
                assert!((a.orientation_deg, a.flip_x) != (b.orientation_deg, b.flip_x));
            }
        }
        assert_eq!((all[0].orientation_deg, all[0].flip_x), (90.0, false));
    }

    #[test]
    fn an_absurd_set_up_is_refused_by_the_profile_check() {
        let s = ImagingSetup { focal_length_mm: 1.0, ..setup() };
        assert!(s.profile().unwrap_err().to_string().contains("focal_plane_scale"));
    }
}
