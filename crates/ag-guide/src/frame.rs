//! Device frames to FITS and back: the camera's header cards become FITS keywords.

use ag_devices::{CardValue, Frame};
use ag_imaging::{Header, Image, Value};

/// A camera frame as a FITS image.
pub fn to_image(frame: &Frame) -> Image {
    Image { nx: frame.nx, ny: frame.ny, data: frame.data.clone(), header: header_of(frame) }
}

/// A camera frame's header cards as a FITS header (no copy of the pixels).
pub fn header_of(frame: &Frame) -> Header {
    let mut header = Header::new();
    for (k, v, c) in &frame.header {
        let v = match v {
            CardValue::Real(x) => Value::Float(*x),
            CardValue::Int(i) => Value::Int(*i),
            CardValue::Text(s) => Value::Str(s.clone()),
            CardValue::Bool(b) => Value::Logical(*b),
        };
        header.set(k, v, c);
    }
    header
}
