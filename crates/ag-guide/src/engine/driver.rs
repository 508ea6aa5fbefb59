//! Running an engine against devices until the OB ends (batch runs: `simulate`, `campaign`,
//! tests, benches). Each request is carried out at once and its answer fed back; telemetry rows
//! go to `record` as they come, before the next device action.

use ag_catalog::CatalogueSource;
use ag_devices::{Camera, Clock, ExposeRequest, Tcs};

use super::{Engine, Event, ModeLogic, ObOutcome, Output, Request};
use crate::error::{invalid, Result};
use crate::telemetry::TelemetryRow;

/// Carry out one request on the devices; the answer as the engine's next event.
pub fn perform(
    request: Request,
    tcs: &mut dyn Tcs,
    camera: &mut dyn Camera,
    clock: &dyn Clock,
    catalogue: Option<&dyn CatalogueSource>,
) -> Event {
    let done = |r: std::result::Result<(), ag_devices::DeviceError>| match r {
        Ok(()) => Event::Done,
        Err(e) => Event::DeviceError(e),
    };
    match request {
        Request::Catalogue(q) => match catalogue {
            Some(c) => Event::Catalogue(c.cone(q.ra_deg, q.dec_deg, q.radius_deg, Some(q.g_max))),
            None => Event::Catalogue(Err(ag_catalog::CatalogError::BadQuery(
                "this run has no catalogue, and the mode needs one".into(),
            ))),
        },
        Request::Expose { exposure_s } => match camera.expose(&ExposeRequest { exposure_s, window: None }) {
            Ok(f) => Event::Frame(f),
            Err(e) => Event::DeviceError(e),
        },
        Request::Wait(s) => {
            clock.sleep(s);
            Event::Timer
        }
        Request::Offset { dx_arcsec, dy_arcsec } => done(tcs.offset(dx_arcsec, dy_arcsec)),
        Request::RotatorOffset(d) => done(tcs.rotator_offset(d)),
        Request::SetGuiding(on) => done(tcs.set_guiding(on)),
        Request::Guide(c) => done(tcs.guide(c)),
        Request::MoveField(p) => done(tcs.move_field(p)),
    }
}

/// Run the engine from its start to the end of the OB. `record` receives every telemetry row
/// with the TCS (a simulator adds its truth), `notice` every notice.
pub fn drive<M: ModeLogic>(
    engine: &mut Engine<M>,
    tcs: &mut dyn Tcs,
    camera: &mut dyn Camera,
    clock: &dyn Clock,
    catalogue: Option<&dyn CatalogueSource>,
    record: &mut dyn FnMut(TelemetryRow, &dyn Tcs),
) -> Result<ObOutcome> {
    let mut event = Event::Start;
    loop {
        let mut request = None;
        for o in engine.step(event, &*tcs) {
            match o {
                Output::Telemetry(row) => record(*row, &*tcs),
                Output::Request(r) => request = Some(r),
                Output::Notice(_) => {}
                Output::Finished(r) => return r,
            }
        }
        let Some(r) = request else {
            return Err(invalid!(
                "the engine waits for a command in state {:?}, and a batch run sends none",
                engine.state()
            ));
        };
        event = perform(r, tcs, camera, clock, catalogue);
    }
}
