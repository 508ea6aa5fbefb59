//! The chain against ERFA (the C library, through `erfars`): an independent implementation of
//! the same IAU models. Tolerance 1 mas on the sky (the requirement); the actual
//! agreement is far better and is printed.
//!
//! Reference path: `eraPmsafe` from the catalogue epoch to the date (rigorous space motion, as
//! the issue asks), then `eraApci13` + `eraAtciq` with the proper-motion interval set to zero
//! (so only the Roemer delay of the propagated motion remains, as in weave-ag; apparent RA =
//! ri - eo), then `eraAtio13` (CIRS to observed; observed RA w.r.t. the equinox = rob - eo).
//! weave-ag uses SOFA only for the per-frame parameters and does the per-star arithmetic itself
//! on vectors, so wiring, unit and sign errors all show.
//!
//! A second, looser check compares with the common shortcut (`eraPmsafe` to J2000.0, then
//! `eraAtci13` propagating linearly to the date): the two differ only by the light-time terms of
//! the propagation, up to a few tenths of a mas for nearby, fast stars.

use ag_astrometry::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha20Rng;

const MAS: f64 = 1.0 / 3_600_000.0; // degrees
const TOL_MAS: f64 = 1.0;
/// What the implementations actually achieve against the same reference path: both evaluate
/// identical formulae in double precision (worst seen: 5e-4 mas), so 10 micro-arcseconds is a bug.
const TIGHT_MAS: f64 = 1e-2;

struct Case {
    utc: (i32, i32, i32, i32, i32, f64),
    site: Site,
    eop: EarthOrientation,
    weather: Weather,
    star: CatalogueStar,
}

struct Erfa {
    ra_app: f64,
    dec_app: f64,
    az: f64,
    zd: f64,
    ha: f64,
    dec_obs: f64,
    ra_obs: f64,
}

fn erfa(c: &Case, to_date: bool) -> Erfa {
    use erfars::*;
    let (y, mo, d, h, mi, s) = c.utc;
    let ((u1, u2), _) = timescales::Dtf2d(true, y, mo, d, h, mi, s).unwrap();
    let ((tai1, tai2), _) = timescales::Utctai(u1, u2).unwrap();
    let (tt1, tt2) = timescales::Taitt(tai1, tai2);
    let st = &c.star;
    let dec = st.dec_deg.to_radians();
    let pmr = st.pmra_masyr * MAS.to_radians() / dec.cos();
    let pmd = st.pmdec_masyr * MAS.to_radians();
    let (e1, e2) = calendar::Epj2jd(st.ref_epoch_jyear);
    let (ri, di, eo) = if to_date {
        let ((ra2, dec2, pmr2, pmd2, px2, rv2), _) = astrometry::Pmsafe(
            st.ra_deg.to_radians(),
            dec,
            pmr,
            pmd,
            st.parallax_mas / 1000.0,
            st.rv_kms,
            e1,
            e2,
            tt1,
            tt2,
        )
        .unwrap();
        let mut astrom = Astrom::default();
        let eo = astrometry::Apci13(tt1, tt2, &mut astrom);
        astrom.pmt = 0.0;
        let (ri, di) = astrometry::Atciq(ra2, dec2, pmr2, pmd2, px2, rv2, &astrom);
        (ri, di, eo)
    } else {
        let ((ra2, dec2, pmr2, pmd2, px2, rv2), _) = astrometry::Pmsafe(
            st.ra_deg.to_radians(),
            dec,
            pmr,
            pmd,
            st.parallax_mas / 1000.0,
            st.rv_kms,
            e1,
            e2,
            2451545.0,
            0.0,
        )
        .unwrap();
        astrometry::Atci13(ra2, dec2, pmr2, pmd2, px2, rv2, tt1, tt2)
    };
    let w = &c.weather;
    let ((aob, zob, hob, dob, rob), _) = astrometry::Atio13(
        ri,
        di,
        u1,
        u2,
        c.eop.dut1_s,
        c.site.longitude_rad,
        c.site.latitude_rad,
        c.site.height_m,
        c.eop.xp_rad,
        c.eop.yp_rad,
        w.pressure_hpa,
        w.temperature_c,
        w.relative_humidity,
        w.wavelength_um,
    )
    .unwrap();
    let anp = |a: f64| a.rem_euclid(std::f64::consts::TAU);
    Erfa { ra_app: anp(ri - eo), dec_app: di, az: aob, zd: zob, ha: hob, dec_obs: dob, ra_obs: anp(rob - eo) }
}

/// Angle difference in mas, wrapped.
fn dmas(a_rad: f64, b_rad: f64) -> f64 {
    let mut d = (a_rad - b_rad).rem_euclid(std::f64::consts::TAU);
    if d > std::f64::consts::PI {
        d -= std::f64::consts::TAU;
    }
    d.to_degrees() / MAS
}

fn random_case(rng: &mut ChaCha20Rng) -> Case {
    let utc = (
        rng.gen_range(2020..=2030),
        rng.gen_range(1..=12),
        rng.gen_range(1..=28),
        rng.gen_range(0..24),
        rng.gen_range(0..60),
        rng.gen_range(0.0..59.999),
    );
    let site = if rng.gen_bool(0.5) {
        Site::wht()
    } else {
        Site::from_degrees(rng.gen_range(-180.0..180.0), rng.gen_range(-70.0..70.0), rng.gen_range(0.0..4500.0))
    };
    let eop =
        EarthOrientation::from_arcsec(rng.gen_range(-0.9..0.9), rng.gen_range(-0.5..0.5), rng.gen_range(-0.5..0.5));
    let weather = Weather {
        temperature_c: rng.gen_range(-15.0..30.0),
        pressure_hpa: if rng.gen_bool(0.1) { 0.0 } else { rng.gen_range(550.0..1050.0) },
        relative_humidity: rng.gen_range(0.0..1.0),
        wavelength_um: rng.gen_range(0.35..1.0),
    };
    // Uniform on the sphere.
    let ra_deg = rng.gen_range(0.0..360.0);
    let dec_deg = (rng.gen_range(-1.0f64..1.0)).asin().to_degrees();
    let kind = rng.gen_range(0..10);
    let (pmra, pmdec) = match kind {
        0..=1 => (0.0, 0.0),
        2..=5 => (rng.gen_range(-50.0..50.0), rng.gen_range(-50.0..50.0)),
        _ => (rng.gen_range(-8000.0..8000.0), rng.gen_range(-8000.0..8000.0)),
    };
    let parallax_mas = if rng.gen_bool(0.2) {
        0.0
    } else if kind >= 6 {
        rng.gen_range(50.0..800.0)
    } else {
        rng.gen_range(0.0..20.0)
    };
    let rv_kms = if rng.gen_bool(0.3) { 0.0 } else { rng.gen_range(-300.0..300.0) };
    let ref_epoch_jyear = [2016.0, 2015.5, 2000.0][rng.gen_range(0..3)];
    Case {
        utc,
        site,
        eop,
        weather,
        star: CatalogueStar {
            ra_deg,
            dec_deg,
            pmra_masyr: pmra,
            pmdec_masyr: pmdec,
            parallax_mas,
            rv_kms,
            ref_epoch_jyear,
        },
    }
}

fn conditions(c: &Case) -> ObservingConditions {
    let (y, mo, d, h, mi, s) = c.utc;
    ObservingConditions {
        utc: UtcTime::from_calendar(y, mo, d, h, mi, s).unwrap(),
        site: c.site,
        eop: c.eop,
        weather: c.weather,
    }
}

#[test]
fn apparent_and_observed_places_agree_with_erfa_to_a_milliarcsecond() {
    let mut rng = ChaCha20Rng::seed_from_u64(20261213);
    let mut worst = [0.0f64; 6];
    let mut n = 0;
    let mut cache = EphemerisCache::new();
    let barnard = CatalogueStar {
        ra_deg: 269.44850252543836,
        dec_deg: 4.739420051112412,
        pmra_masyr: -801.551,
        pmdec_masyr: 10362.394,
        parallax_mas: 546.976,
        rv_kms: -110.47,
        ref_epoch_jyear: 2016.0,
    };
    while n < 3000 {
        let mut c = random_case(&mut rng);
        if n % 50 == 0 {
            c.star = barnard;
        }
        let e = erfa(&c, true);
        if e.zd.to_degrees() > 75.0 {
            continue;
        }
        n += 1;
        // Alternate between fresh evaluation and the interpolating cache: both must agree.
        let sky = if n % 2 == 0 {
            SkyFrame::new(&conditions(&c)).unwrap()
        } else {
            cache.sky_frame(&conditions(&c)).unwrap()
        };
        let star = PreparedStar::propagate(&c.star, sky.tt()).unwrap();
        let app = sky.apparent(&star);
        let (ra_app, dec_app) = sky.apparent_ra_dec(&app);
        let obs = sky.observed(&app);
        let (ha, dec_obs, _ra_cio, ra_obs) = sky.observed_ha_dec_ra(&obs);
        let zd = obs.zenith_distance_rad();
        let d = [
            dmas(ra_app, e.ra_app) * e.dec_app.cos(),
            dmas(dec_app, e.dec_app),
            dmas(zd, e.zd),
            dmas(obs.azimuth_rad(), e.az) * e.zd.sin(),
            dmas(ha, e.ha) * e.dec_obs.cos(),
            dmas(ra_obs, e.ra_obs) * e.dec_obs.cos(),
        ];
        assert!(dmas(dec_obs, e.dec_obs).abs() < TOL_MAS);
        for (w, x) in worst.iter_mut().zip(d) {
            *w = w.max(x.abs());
        }
        assert!(
            d.iter().all(|x| x.abs() < TIGHT_MAS),
            "case {n}: differences (mas) {d:?} for {:?} {:?} {:?}",
            c.utc,
            c.star,
            c.weather
        );
    }
    println!("worst differences from ERFA over {n} cases (mas): RA_app cos d {:.2e}, Dec_app {:.2e}, zd {:.2e}, az sin zd {:.2e}, HA cos d {:.2e}, RA_obs cos d {:.2e}", worst[0], worst[1], worst[2], worst[3], worst[4], worst[5]);
}

#[test]
fn standard_coordinates_agree_with_erfa_tangent_projection_of_observed_places() {
    // slaDS2TP on ERFA's observed RA/Dec, against the fused chain. 1 mas in xi, eta.
    let mut rng = ChaCha20Rng::seed_from_u64(7);
    let mut worst = 0.0f64;
    let mut n = 0;
    while n < 500 {
        let c = random_case(&mut rng);
        let centre = CatalogueStar::fixed(c.star.ra_deg, c.star.dec_deg);
        let centre_case = Case { star: centre, ..c };
        let ec = erfa(&centre_case, true);
        if ec.zd.to_degrees() > 70.0 {
            continue;
        }
        n += 1;
        // A star within the 2 deg field.
        let mut star = c.star;
        star.dec_deg = (star.dec_deg + rng.gen_range(-1.0..1.0)).clamp(-89.9, 89.9);
        star.ra_deg += rng.gen_range(-1.0..1.0) / star.dec_deg.to_radians().cos().max(0.05);
        let es = erfa(&Case { star, ..centre_case }, true);
        let ((xi, eta), _) = erfars::gnomonic::Tpxes(es.ra_obs, es.dec_obs, ec.ra_obs, ec.dec_obs).unwrap();
        let geometry = PlateGeometry {
            optics: Optics { focal_length_mm: 1.0, d2: 0.0, d4: 0.0 },
            r0_rad: 0.0,
            x0_mm: 0.0,
            y0_mm: 0.0,
        };
        let frame = FrameAstrometry::new(
            &conditions(&centre_case),
            &Pointing { ra_deg: centre.ra_deg, dec_deg: centre.dec_deg, sky_pa_deg: 0.0 },
            &geometry,
        )
        .unwrap();
        let prepared = PreparedStar::propagate(&star, frame.sky().tt()).unwrap();
        let s = frame.standard(&prepared).unwrap();
        let d = [(s.xi - xi).to_degrees() / MAS, (s.eta - eta).to_degrees() / MAS];
        worst = worst.max(d[0].abs()).max(d[1].abs());
        assert!(d.iter().all(|x| x.abs() < TIGHT_MAS), "{d:?}");
    }
    println!("worst xi/eta difference from ERFA tpxes over {n} fields: {worst:.2e} mas");
}

#[test]
fn the_linear_shortcut_through_j2000_agrees_to_a_milliarcsecond_too() {
    let mut rng = ChaCha20Rng::seed_from_u64(99);
    let mut worst = 0.0f64;
    let mut n = 0;
    while n < 1000 {
        let c = random_case(&mut rng);
        let e = erfa(&c, false);
        if e.zd.to_degrees() > 75.0 {
            continue;
        }
        n += 1;
        let sky = SkyFrame::new(&conditions(&c)).unwrap();
        let obs = sky.observed(&sky.apparent(&PreparedStar::propagate(&c.star, sky.tt()).unwrap()));
        let d = [dmas(obs.zenith_distance_rad(), e.zd), dmas(obs.azimuth_rad(), e.az) * e.zd.sin()];
        worst = worst.max(d[0].abs()).max(d[1].abs());
        assert!(d.iter().all(|x| x.abs() < TOL_MAS), "{d:?} {:?}", c.star);
    }
    println!("worst difference from the J2000 linear shortcut over {n} cases: {worst:.3} mas");
}

/// Places of date (for INDI mounts) against ERFA's own `Atci13` and `Eo06a`, and round trips:
/// 1 micro-arcsecond, the double-precision noise of these routines, far below any pointing.
#[test]
fn places_of_date_match_erfa_and_round_trip() {
    let utc = ag_astrometry::UtcTime::parse_iso("2026-12-17T01:30:00Z").unwrap();
    let tt = utc.tt().unwrap();
    for (ra, dec) in [(165.0, 35.0), (0.1, -89.0), (359.9, 10.0), (80.0, 89.5)] {
        let (r, d) = ag_astrometry::icrs_to_equinox_of_date(ra, dec, utc).unwrap();
        let (ri, di, eo) =
            erfars::astrometry::Atci13(f64::to_radians(ra), f64::to_radians(dec), 0.0, 0.0, 0.0, 0.0, tt.jd1, tt.jd2);
        let e_ra = (ri - eo).to_degrees().rem_euclid(360.0);
        assert!(
            ((r - e_ra + 540.0) % 360.0 - 180.0).abs() * 3600e6 * f64::to_radians(d).cos() < 1.0,
            "{ra} {dec}: {r} vs {e_ra}"
        );
        assert!((d - di.to_degrees()).abs() * 3600e6 < 1.0);
        assert!((eo - erfars::precnutpolar::Eo06a(tt.jd1, tt.jd2)).abs() * 206_264.8e6 < 1.0);
        let (rb, db) = ag_astrometry::equinox_of_date_to_icrs(r, d, utc).unwrap();
        let dra = ((rb - ra + 540.0) % 360.0 - 180.0) * f64::to_radians(dec).cos();
        assert!(dra.abs() * 3600e6 < 1.0 && (db - dec).abs() * 3600e6 < 1.0, "{ra} {dec}: back {rb} {db}");
    }
}
