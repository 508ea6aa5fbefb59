//! The sky half of the chain: mean ICRS -> geocentric apparent -> observed, and back.
//!
//! [`SkyFrame`] holds everything that depends only on time, site, Earth orientation and weather
//! (the analogue of `eraApci13` + `eraApio13`, i.e. of SLALIB's `slaMAPPA` + `slaAOPPA`), so that
//! each star then costs a few dozen floating-point operations. The per-star arithmetic mirrors
//! SOFA's `iauAtciq` (parallax and space motion, light deflection by the Sun, aberration,
//! bias-precession-nutation) and `iauAtioq` (Earth rotation, polar motion, diurnal aberration,
//! refraction with the `A tan z + B tan^3 z` model and its Newton-Raphson correction), written
//! on vectors so the hot path needs no trigonometry. The inverses are iterated to machine
//! precision, so that detector -> sky -> detector closes to far below a micro-pixel.

use crate::error::AstrometryError;
use crate::linalg::{add_scaled, c2s, cross, dot, mtxv, mxm, mxv, normalize, s2c, sub, M3, V3};
use crate::observer::ObservingConditions;
use crate::star::PreparedStar;
use crate::time::TtEpoch;

/// Schwarzschild radius of the Sun (au), SOFA `ERFA_SRS`.
const SCHWARZSCHILD_SUN_AU: f64 = 1.97412574336e-8;
/// `iauAtioq`: minimum cos(alt) and sin(alt) used in the refraction formula.
const CELMIN: f64 = 1e-6;
const SELMIN: f64 = 0.05;

/// A geocentric apparent place (true equator and equinox of date, as `slaMAP` returns),
/// held as the CIRS unit vector it is equivalent to.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Apparent {
    pub(crate) cirs: V3,
}

/// An observed place (as `slaAOP` returns), held as the refracted unit vector in the local
/// horizon frame (x to the South, y to the East, z to the zenith, as in `iauAtioq`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Observed {
    pub(crate) ae: V3,
}

impl Observed {
    /// From a horizon-frame vector (x South, y East, z zenith; need not be unit).
    pub fn from_horizon(v: [f64; 3]) -> Self {
        Observed { ae: crate::linalg::normalize(&v) }
    }

    /// The horizon-frame unit vector (x South, y East, z zenith).
    pub fn horizon(&self) -> [f64; 3] {
        self.ae
    }

    /// Azimuth, N = 0, E = 90 degrees (radians, 0..2pi).
    pub fn azimuth_rad(&self) -> f64 {
        let [x, y, _] = self.ae;
        if x != 0.0 || y != 0.0 {
            crate::linalg::anp(y.atan2(-x))
        } else {
            0.0
        }
    }

    /// Observed (refracted) zenith distance (radians).
    pub fn zenith_distance_rad(&self) -> f64 {
        let [x, y, z] = self.ae;
        (x * x + y * y).sqrt().atan2(z)
    }
}

/// Star-independent parameters for one instant, site and weather.
#[derive(Debug, Clone, PartialEq)]
pub struct SkyFrame {
    tt: TtEpoch,
    /// Barycentric position of the geocentre (au).
    eb: V3,
    /// Heliocentric direction of the geocentre (unit vector).
    eh: V3,
    /// Sun-geocentre distance (au).
    em: f64,
    /// Barycentric velocity of the geocentre (units of c).
    v: V3,
    /// sqrt(1 - |v|^2).
    bm1: f64,
    /// GCRS to CIRS (bias-precession-nutation, CIO based).
    bpn: M3,
    /// Equation of the origins, ERA - GST (radians).
    eo: f64,
    /// Local Earth rotation angle (radians).
    eral: f64,
    /// CIRS to local -HA/Dec (Earth rotation then polar motion).
    cirs_to_hd: M3,
    /// GCRS (aberrated) straight to the horizon frame, before diurnal aberration; see
    /// [`SkyFrame::topocentric_from_gcrs`].
    gcrs_to_ae: M3,
    /// Magnitude of the diurnal aberration vector (units of c).
    diurab: f64,
    sphi: f64,
    cphi: f64,
    /// Refraction constants A and B (radians), `iauRefco`.
    refa: f64,
    refb: f64,
}

impl SkyFrame {
    /// Compute the per-frame parameters (the `eraApco13` analogue), evaluating the Earth
    /// ephemeris and precession-nutation series afresh. Fails, naming the problem, on invalid
    /// time, site, Earth orientation or weather. An AG that takes frames every few seconds
    /// should use [`EphemerisCache::sky_frame`] instead, which gives the same result to a
    /// fraction of a micro-arcsecond at a tenth of the cost.
    pub fn new(conditions: &ObservingConditions) -> Result<Self, AstrometryError> {
        conditions.validate()?;
        let tt = conditions.utc.tt()?;
        Self::from_terms(conditions, tt, &SlowTerms::evaluate(tt, &conditions.utc.to_iso())?)
    }

    /// As [`SkyFrame::new`], with the slow terms interpolated from a per-thread
    /// [`EphemerisCache`] (the same to a fraction of a micro-arcsecond, a tenth of the cost).
    /// The result depends only on `conditions`, not on what the thread asked before: the cache's
    /// nodes sit on a fixed grid.
    pub fn cached(conditions: &ObservingConditions) -> Result<Self, AstrometryError> {
        thread_local! {
            static CACHE: std::cell::RefCell<EphemerisCache> = std::cell::RefCell::new(EphemerisCache::new());
        }
        CACHE.with(|c| c.borrow_mut().sky_frame(conditions))
    }

    /// Build from the slowly varying terms (evaluated or interpolated for `tt`).
    fn from_terms(conditions: &ObservingConditions, tt: TtEpoch, terms: &SlowTerms) -> Result<Self, AstrometryError> {
        use sofars::astro::{apcg, apio, refco, IauAstrom};
        let (ut11, ut12) = conditions.utc.ut1(conditions.eop.dut1_s)?;
        let mut astrom = IauAstrom::default();
        apcg(tt.jd1, tt.jd2, &terms.ebpv, &terms.ehp, &mut astrom);
        astrom.bpn = terms.bpn;
        let eo = terms.eo;
        let theta = sofars::erst::era00(ut11, ut12);
        let sp = sofars::pnp::sp00(tt.jd1, tt.jd2);
        let w = conditions.weather;
        let (refa, refb) = refco(w.pressure_hpa, w.temperature_c, w.relative_humidity, w.wavelength_um);
        let site = conditions.site;
        apio(
            sp,
            theta,
            site.longitude_rad,
            site.latitude_rad,
            site.height_m,
            conditions.eop.xp_rad,
            conditions.eop.yp_rad,
            refa,
            refb,
            &mut astrom,
        );

        // CIRS -> -HA/Dec: rotate by the local ERA (as s2c(ri - eral, di) does), then polar motion.
        let (se, ce) = astrom.eral.sin_cos();
        let rz = [[ce, se, 0.0], [-se, ce, 0.0], [0.0, 0.0, 1.0]];
        let (sx, cx) = astrom.xpl.sin_cos();
        let (sy, cy) = astrom.ypl.sin_cos();
        let polar = [[cx, 0.0, sx], [sx * sy, cy, -cx * sy], [-sx * cy, sy, cx * cy]];
        let cirs_to_hd = mxm(&polar, &rz);
        let (sphi, cphi) = (astrom.sphi, astrom.cphi);
        let hd_to_ae = [[sphi, 0.0, -cphi], [0.0, 1.0, 0.0], [cphi, 0.0, sphi]];
        let gcrs_to_ae = mxm(&hd_to_ae, &mxm(&cirs_to_hd, &astrom.bpn));
        Ok(SkyFrame {
            tt,
            eb: astrom.eb,
            eh: astrom.eh,
            em: astrom.em,
            v: astrom.v,
            bm1: astrom.bm1,
            bpn: astrom.bpn,
            eo,
            eral: astrom.eral,
            cirs_to_hd,
            gcrs_to_ae,
            diurab: astrom.diurab,
            sphi,
            cphi,
            refa,
            refb,
        })
    }

    /// The TT epoch of this frame.
    pub fn tt(&self) -> TtEpoch {
        self.tt
    }

    /// Equation of the origins, ERA - GST (radians).
    pub fn equation_of_origins_rad(&self) -> f64 {
        self.eo
    }

    /// Refraction constants (A, B) in radians, `dZ = A tan Z + B tan^3 Z`.
    pub fn refraction_constants(&self) -> (f64, f64) {
        (self.refa, self.refb)
    }

    /// Geocentric, aberrated direction in the GCRS (`iauAtciq` up to, not including, BPN).
    #[inline(always)]
    fn gcrs(&self, star: &PreparedStar) -> V3 {
        let p = star.direction(&self.tt, &self.eb);
        // Light deflection by the Sun (iauLdsun -> iauLd, bm = 1).
        let em2 = (self.em * self.em).max(1.0);
        let dlim = 1e-6 / em2;
        let e = &self.eh;
        let qdqpe = p[0] * (p[0] + e[0]) + p[1] * (p[1] + e[1]) + p[2] * (p[2] + e[2]);
        let w = SCHWARZSCHILD_SUN_AU / self.em / qdqpe.max(dlim);
        let eq = cross(e, &p);
        let peq = cross(&p, &eq);
        let pnat = add_scaled(&p, w, &peq);
        // Aberration (iauAb).
        let v = &self.v;
        let pdv = dot(&pnat, v);
        let w1 = 1.0 + pdv / (1.0 + self.bm1);
        let w2 = SCHWARZSCHILD_SUN_AU / self.em;
        let q = [
            pnat[0] * self.bm1 + w1 * v[0] + w2 * (v[0] - pdv * pnat[0]),
            pnat[1] * self.bm1 + w1 * v[1] + w2 * (v[1] - pdv * pnat[1]),
            pnat[2] * self.bm1 + w1 * v[2] + w2 * (v[2] - pdv * pnat[2]),
        ];
        normalize(&q)
    }

    /// Mean ICRS (with space motion and parallax) to geocentric apparent: the `slaMAP` step.
    pub fn apparent(&self, star: &PreparedStar) -> Apparent {
        Apparent { cirs: mxv(&self.bpn, &self.gcrs(star)) }
    }

    /// An apparent place from its right ascension (true equinox of date) and declination.
    pub fn apparent_from_ra_dec(&self, ra_app_rad: f64, dec_app_rad: f64) -> Apparent {
        Apparent { cirs: s2c(ra_app_rad + self.eo, dec_app_rad) }
    }

    /// Apparent right ascension (true equinox of date, 0..2pi) and declination (radians).
    pub fn apparent_ra_dec(&self, a: &Apparent) -> (f64, f64) {
        let (ri, di) = c2s(&a.cirs);
        (crate::linalg::anp(ri - self.eo), di)
    }

    /// Inverse of [`SkyFrame::apparent`] for a source without space motion or parallax:
    /// ICRS (astrometric) RA (0..2pi) and Dec in radians.
    pub fn icrs_from_apparent(&self, a: &Apparent) -> (f64, f64) {
        let target = mtxv(&self.bpn, &a.cirs);
        let mut p = target;
        for _ in 0..8 {
            let f = self.gcrs(&PreparedStar::from_unit_vector(p, self.tt));
            let d = sub(&target, &f);
            p = normalize(&add_scaled(&p, 1.0, &d));
            if d.iter().all(|c| c.abs() < 1e-17) {
                break;
            }
        }
        let (ra, dec) = c2s(&p);
        (crate::linalg::anp(ra), dec)
    }

    /// Diurnal aberration in the horizon frame (iauAtioq), from the un-aberrated horizon vector.
    /// The matrix from -HA/Dec to Az/El leaves the y axis alone, so the aberration, applied
    /// along y in -HA/Dec, can be applied after the rotation.
    #[inline(always)]
    fn diurnal(&self, m: &V3) -> V3 {
        let f = 1.0 - self.diurab * m[1];
        [f * m[0], f * (m[1] + self.diurab), f * m[2]]
    }

    /// Topocentric (diurnally aberrated, unrefracted) horizon vector from the GCRS direction.
    #[inline(always)]
    fn topocentric_from_gcrs(&self, g: &V3) -> V3 {
        self.diurnal(&mxv(&self.gcrs_to_ae, g))
    }

    /// Apply refraction to a topocentric horizon vector (iauAtioq).
    #[inline(always)]
    pub(crate) fn refract(&self, t: &V3) -> V3 {
        let [xaet, yaet, zaet] = *t;
        let r = (xaet * xaet + yaet * yaet).sqrt().max(CELMIN);
        let z = zaet.max(SELMIN);
        let tz = r / z;
        let w = self.refb * tz * tz;
        let del = (self.refa + w) * tz / (1.0 + (self.refa + 3.0 * w) / (z * z));
        let cosdel = 1.0 - del * del / 2.0;
        let f = cosdel - del * z / r;
        [xaet * f, yaet * f, cosdel * zaet + del * r]
    }

    /// Inverse of [`SkyFrame::refract`], iterated to machine precision.
    pub(crate) fn unrefract(&self, o: &V3) -> V3 {
        let mut t = *o;
        for _ in 0..30 {
            let d = sub(o, &self.refract(&t));
            t = normalize(&add_scaled(&t, 1.0, &d));
            if d.iter().all(|c| c.abs() < 1e-17) {
                break;
            }
        }
        t
    }

    /// Apparent to observed: the `slaAOP` step (Earth rotation, polar motion, diurnal
    /// aberration, refraction).
    pub fn observed(&self, a: &Apparent) -> Observed {
        Observed { ae: self.refract(&self.topocentric(a)) }
    }

    /// The unrefracted (topocentric) horizon vector of an apparent place: the observed place
    /// as it would be without an atmosphere.
    pub(crate) fn topocentric(&self, a: &Apparent) -> V3 {
        let hd = mxv(&self.cirs_to_hd, &a.cirs);
        let (sphi, cphi) = (self.sphi, self.cphi);
        self.diurnal(&[sphi * hd[0] - cphi * hd[2], hd[1], cphi * hd[0] + sphi * hd[2]])
    }

    /// Fused mean ICRS -> observed horizon vector (the hot path; equal to
    /// `observed(apparent(star))` to rounding).
    #[inline(always)]
    pub(crate) fn observed_vector(&self, star: &PreparedStar) -> V3 {
        self.refract(&self.topocentric_from_gcrs(&self.gcrs(star)))
    }

    /// Inverse of [`SkyFrame::observed`].
    pub fn apparent_from_observed(&self, o: &Observed) -> Apparent {
        let t = self.unrefract(&o.ae);
        // Undo diurnal aberration by iteration on the direction.
        let mut m = t;
        for _ in 0..8 {
            let d = sub(&t, &self.diurnal(&m));
            m = normalize(&add_scaled(&m, 1.0, &d));
            if d.iter().all(|c| c.abs() < 1e-17) {
                break;
            }
        }
        let (sphi, cphi) = (self.sphi, self.cphi);
        let hd = [sphi * m[0] + cphi * m[2], m[1], -cphi * m[0] + sphi * m[2]];
        Apparent { cirs: normalize(&mtxv(&self.cirs_to_hd, &hd)) }
    }

    /// Observed hour angle (positive west, -pi..pi), declination, and right ascension with
    /// respect to the CIO and to the true equinox (0..2pi), all radians, as `iauAtioq` returns
    /// them (`hob`, `dob`, `rob`) plus `rob - eo`.
    pub fn observed_ha_dec_ra(&self, o: &Observed) -> (f64, f64, f64, f64) {
        let [x, y, z] = o.ae;
        let v = [self.sphi * x + self.cphi * z, y, -self.cphi * x + self.sphi * z];
        let (hm, dec) = c2s(&v);
        let ra_cio = crate::linalg::anp(self.eral + hm);
        let ra_eqx = crate::linalg::anp(ra_cio - self.eo);
        (crate::linalg::anpm(-hm), dec, ra_cio, ra_eqx)
    }

    /// The unrefracted (topocentric, diurnally aberrated) horizon vector of an apparent place,
    /// in the `iauAtioq` horizon frame (x South, y East, z zenith).
    pub fn topocentric_horizon(&self, a: &Apparent) -> [f64; 3] {
        self.topocentric(a)
    }

    /// Magnitude of the diurnal aberration (units of c); it displaces every direction towards the
    /// East point of the horizon frame (+y).
    pub fn diurnal_aberration(&self) -> f64 {
        self.diurab
    }

    /// The horizon-frame vector refracted as the chain refracts it.
    pub fn refract_horizon(&self, t: &[f64; 3]) -> [f64; 3] {
        self.refract(t)
    }

    /// The celestial pole of the observed RA/Dec frame, in the horizon frame (x South, y East,
    /// z zenith).
    pub fn pole_horizon(&self) -> [f64; 3] {
        self.pole_ae()
    }

    /// The geometric horizon-frame direction of an apparent place (Earth rotation and polar
    /// motion only: no diurnal aberration, no refraction).
    pub fn horizon_of_apparent(&self, a: &Apparent) -> [f64; 3] {
        let hd = mxv(&self.cirs_to_hd, &a.cirs);
        let (sphi, cphi) = (self.sphi, self.cphi);
        [sphi * hd[0] - cphi * hd[2], hd[1], cphi * hd[0] + sphi * hd[2]]
    }

    /// The Earth's rotation axis (the CIP) in the horizon frame: the observed pole displaced by
    /// polar motion. The sky turns about this axis.
    pub fn rotation_axis_horizon(&self) -> [f64; 3] {
        // CIRS z through Earth rotation (which leaves it) and polar motion, then to Az/El.
        let hd = [self.cirs_to_hd[0][2], self.cirs_to_hd[1][2], self.cirs_to_hd[2][2]];
        let (sphi, cphi) = (self.sphi, self.cphi);
        [sphi * hd[0] - cphi * hd[2], hd[1], cphi * hd[0] + sphi * hd[2]]
    }

    /// The celestial pole of the observed RA/Dec frame, in the horizon frame.
    pub(crate) fn pole_ae(&self) -> V3 {
        [-self.cphi, 0.0, self.sphi]
    }
}

impl PreparedStar {
    /// A fixed direction given as a unit vector.
    pub(crate) fn from_unit_vector(p: V3, epoch: TtEpoch) -> Self {
        PreparedStar { p, pm: [0.0; 3], parallax_rad: 0.0, epoch }
    }
}

/// The slowly varying, expensive part of a [`SkyFrame`]: the Earth's barycentric and
/// heliocentric ephemeris (SOFA `epv00`, about 1700 trigonometric terms) and the CIO-based
/// bias-precession-nutation matrix with the equation of the origins (IAU 2006/2000A,
/// `pnm06a` + `s06`, about 1400 terms). Together they cost about 50 us.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SlowTerms {
    ebpv: [[f64; 3]; 2],
    ehp: V3,
    bpn: M3,
    eo: f64,
}

impl SlowTerms {
    /// Evaluate the series for `tt` (`what` names the instant in errors).
    pub fn evaluate(tt: TtEpoch, what: &str) -> Result<Self, AstrometryError> {
        let (ehpv, ebpv) = sofars::eph::epv00(tt.jd1, tt.jd2).ok_or(AstrometryError::InvalidTime {
            text: what.to_string(),
            reason: "outside the range of the SOFA Earth ephemeris (epv00)".into(),
        })?;
        // Equinox-based BPN matrix, IAU 2006/2000A, then the CIO-based one from X, Y, s.
        let r = sofars::pnp::pnm06a(tt.jd1, tt.jd2);
        let (x, y) = sofars::pnp::bpn2xy(&r);
        let s = sofars::pnp::s06(tt.jd1, tt.jd2, x, y);
        Ok(SlowTerms { ebpv, ehp: ehpv[0], bpn: sofars::pnp::c2ixys(x, y, s), eo: sofars::pnp::eors(&r, s) })
    }

    /// Three-point Lagrange interpolation on a uniform grid: `a`, `b`, `c` at u = -1, 0, +1.
    fn interpolate(a: &SlowTerms, b: &SlowTerms, c: &SlowTerms, u: f64) -> SlowTerms {
        let (wa, wb, wc) = (0.5 * u * (u - 1.0), 1.0 - u * u, 0.5 * u * (u + 1.0));
        let f = |x: f64, y: f64, z: f64| wa * x + wb * y + wc * z;
        let mut out = *b;
        for i in 0..2 {
            for j in 0..3 {
                out.ebpv[i][j] = f(a.ebpv[i][j], b.ebpv[i][j], c.ebpv[i][j]);
            }
        }
        for j in 0..3 {
            out.ehp[j] = f(a.ehp[j], b.ehp[j], c.ehp[j]);
            for k in 0..3 {
                out.bpn[j][k] = f(a.bpn[j][k], b.bpn[j][k], c.bpn[j][k]);
            }
        }
        out.eo = f(a.eo, b.eo, c.eo);
        out
    }
}

/// Node spacing of the [`EphemerisCache`] (days): one hour.
///
/// Interpolation error of a three-point rule is about `A (w h)^3 / 15` for a term of amplitude
/// A and angular frequency w. The fastest terms that matter are the Moon's 27.3-day wobble of
/// the Earth's velocity (8.5 mas of aberration) and the 13.66-day nutation term (0.23 arcsec):
/// with h = 1 hour the errors are 5e-7 mas and 1e-4 mas. The test suite checks the cached
/// frames against ERFA.
const NODE_STEP_DAYS: f64 = 1.0 / 24.0;

/// Evaluates [`SlowTerms`] on a one-hour grid and interpolates between the nodes, so that a
/// per-frame [`SkyFrame`] costs a few microseconds instead of about 50 (one full evaluation per
/// hour of observing). Holds only a handful of nodes; any time may be asked in any order.
#[derive(Debug, Clone, Default)]
pub struct EphemerisCache {
    nodes: Vec<(i64, SlowTerms)>,
}

impl EphemerisCache {
    /// An empty cache.
    pub fn new() -> Self {
        EphemerisCache::default()
    }

    fn node(&mut self, k: i64) -> Result<SlowTerms, AstrometryError> {
        if let Some((_, t)) = self.nodes.iter().find(|(n, _)| *n == k) {
            return Ok(*t);
        }
        let tt = TtEpoch { jd1: 2451545.0, jd2: k as f64 * NODE_STEP_DAYS };
        let t = SlowTerms::evaluate(tt, &format!("TT JD {}", tt.jd()))?;
        if self.nodes.len() >= 6 {
            // Drop the node farthest from the one just needed.
            if let Some(far) = self.nodes.iter().enumerate().max_by_key(|(_, (n, _))| (n - k).abs()).map(|(i, _)| i) {
                self.nodes.swap_remove(far);
            }
        }
        self.nodes.push((k, t));
        Ok(t)
    }

    /// The slow terms at `tt`, interpolated between the three nearest nodes.
    pub fn terms(&mut self, tt: TtEpoch) -> Result<SlowTerms, AstrometryError> {
        let days = (tt.jd1 - 2451545.0) + tt.jd2;
        if !days.is_finite() || days.abs() > 1.0e6 {
            return Err(AstrometryError::InvalidTime {
                text: format!("TT JD {}", tt.jd()),
                reason: "outside 700 BC..AD 4700".into(),
            });
        }
        let k = (days / NODE_STEP_DAYS).round() as i64;
        let u = days / NODE_STEP_DAYS - k as f64;
        let (a, b, c) = (self.node(k - 1)?, self.node(k)?, self.node(k + 1)?);
        Ok(SlowTerms::interpolate(&a, &b, &c, u))
    }

    /// The per-frame parameters for `conditions`, using interpolated slow terms.
    pub fn sky_frame(&mut self, conditions: &ObservingConditions) -> Result<SkyFrame, AstrometryError> {
        conditions.validate()?;
        let tt = conditions.utc.tt()?;
        let terms = self.terms(tt)?;
        SkyFrame::from_terms(conditions, tt, &terms)
    }
}
