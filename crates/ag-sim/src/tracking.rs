//! Tracking of an alt-az telescope with a field rotator by fourth-order Runge-Kutta integration.
//!
//! The state is the target's geometric topocentric direction in the horizon frame (x South,
//! y East, z zenith, as in SOFA `iauAtioq`); it turns about the Earth's rotation axis (the CIP,
//! which polar motion displaces from the local pole by a fraction of an arcsecond) at the
//! Earth's rotation rate, `dv/dt = omega v x p`. Zenith distance, azimuth and parallactic angle follow
//! from it at every step; integrating the direction instead of the three angles directly avoids
//! their coordinate singularity at the zenith. What the telescope reports is the observed place:
//! the integrated direction displaced by diurnal aberration and refracted, exactly as the chain
//! does it, so the simulated TCS and the astrometry agree (tested: 0.05 arcsec over an hour).

use ag_astrometry::{AstrometryError, Observed, ObservingConditions, PreparedStar, SkyFrame};

/// The Earth's rotation rate (rad per UT1 second): the ERA rate of IAU 2000,
/// 2 pi x 1.00273781191135448 per day.
pub const EARTH_ROTATION_RAD_PER_S: f64 = std::f64::consts::TAU * 1.002_737_811_911_354_5 / 86_400.0;

/// Baseline over which the drift of the apparent place is measured (s).
const DRIFT_BASELINE_S: f64 = 60.0;

/// The tracking state of one target.
#[derive(Debug, Clone, PartialEq)]
pub struct Tracker {
    v: [f64; 3],
    /// The drift of the target's apparent place (aberration, precession-nutation; later the
    /// differential rates of a moving target), per second, in the horizon frame: it turns with
    /// the sky.
    w: [f64; 3],
    /// The Earth's rotation axis (CIP), about which the sky turns.
    axis: [f64; 3],
    /// The pole of the observed RA/Dec frame (for the parallactic angle).
    pole: [f64; 3],
    diurab: f64,
    sky: SkyFrame,
}

fn cross(a: &[f64; 3], b: &[f64; 3]) -> [f64; 3] {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}

fn dot(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn unit(a: [f64; 3]) -> [f64; 3] {
    let n = dot(&a, &a).sqrt();
    [a[0] / n, a[1] / n, a[2] / n]
}

impl Tracker {
    /// Start tracking `target` at the instant and in the weather of `conditions`. The slow drift
    /// of its apparent place is taken from the chain over the first minute and carried along.
    pub fn new(conditions: &ObservingConditions, target: &PreparedStar) -> Result<Self, AstrometryError> {
        let sky = SkyFrame::new(conditions)?;
        let later =
            SkyFrame::new(&ObservingConditions { utc: conditions.utc.plus_seconds(DRIFT_BASELINE_S)?, ..*conditions })?;
        let topo = sky.topocentric_horizon(&sky.apparent(target));
        let d = sky.diurnal_aberration();
        // Remove the diurnal aberration (to first order in d, 1e-12 here).
        let v = unit([topo[0], topo[1] - d, topo[2]]);
        let (h0, h1) =
            (sky.horizon_of_apparent(&sky.apparent(target)), sky.horizon_of_apparent(&later.apparent(target)));
        let w = [0, 1, 2].map(|i| (h1[i] - h0[i]) / DRIFT_BASELINE_S);
        Ok(Tracker { v, w, axis: sky.rotation_axis_horizon(), pole: sky.pole_horizon(), diurab: d, sky })
    }

    /// Time derivative of the state (v, w): the sky turns both; v also drifts by w.
    fn rate(&self, v: &[f64; 3], w: &[f64; 3]) -> ([f64; 3], [f64; 3]) {
        let (a, b) = (cross(v, &self.axis), cross(w, &self.axis));
        let o = EARTH_ROTATION_RAD_PER_S;
        ([o * a[0] + w[0], o * a[1] + w[1], o * a[2] + w[2]], [o * b[0], o * b[1], o * b[2]])
    }

    /// Advance by `dt_s` seconds (one RK4 step).
    pub fn step(&mut self, dt_s: f64) {
        let (v, w) = (self.v, self.w);
        let add = |a: &[f64; 3], k: &[f64; 3], h: f64| [a[0] + h * k[0], a[1] + h * k[1], a[2] + h * k[2]];
        let (k1v, k1w) = self.rate(&v, &w);
        let (k2v, k2w) = self.rate(&add(&v, &k1v, dt_s / 2.0), &add(&w, &k1w, dt_s / 2.0));
        let (k3v, k3w) = self.rate(&add(&v, &k2v, dt_s / 2.0), &add(&w, &k2w, dt_s / 2.0));
        let (k4v, k4w) = self.rate(&add(&v, &k3v, dt_s), &add(&w, &k3w, dt_s));
        let next_v = [0, 1, 2].map(|i| v[i] + dt_s / 6.0 * (k1v[i] + 2.0 * k2v[i] + 2.0 * k3v[i] + k4v[i]));
        let next_w = [0, 1, 2].map(|i| w[i] + dt_s / 6.0 * (k1w[i] + 2.0 * k2w[i] + 2.0 * k3w[i] + k4w[i]));
        self.v = unit(next_v);
        self.w = next_w;
    }

    /// Advance by `total_s` in steps of at most `max_step_s`.
    pub fn advance(&mut self, total_s: f64, max_step_s: f64) {
        let n = (total_s.abs() / max_step_s).ceil().max(1.0) as usize;
        for _ in 0..n {
            self.step(total_s / n as f64);
        }
    }

    /// The observed place now: diurnal aberration, then refraction, as the chain applies them.
    pub fn observed(&self) -> Observed {
        let d = self.diurab;
        let m = self.v;
        let f = 1.0 - d * m[1];
        let topo = [f * m[0], f * (m[1] + d), f * m[2]];
        Observed::from_horizon(self.sky.refract_horizon(&topo))
    }

    /// Observed zenith distance, azimuth (N = 0, E = 90) and parallactic angle (radians; the
    /// angle at the target from the zenith to the pole, positive west of the meridian).
    pub fn zd_az_pa(&self) -> (f64, f64, f64) {
        let o = self.observed();
        let s = o.horizon();
        let zen = [0.0, 0.0, 1.0];
        let towards = |t: &[f64; 3]| {
            let k = dot(t, &s);
            unit([t[0] - k * s[0], t[1] - k * s[1], t[2] - k * s[2]])
        };
        let (uz, up) = (towards(&zen), towards(&self.pole));
        let pa = dot(&s, &cross(&uz, &up)).atan2(dot(&uz, &up));
        (o.zenith_distance_rad(), o.azimuth_rad(), pa)
    }
}
