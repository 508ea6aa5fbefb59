//! Plot helpers: one embedded font (DejaVu Sans, Bitstream Vera licence in `assets/`), so that
//! PNG plots render the same on any machine without system fonts.

use std::sync::Once;

static FONT: &[u8] = include_bytes!("../assets/DejaVuSans.ttf");

/// The font family name to use in plot text styles.
pub const FONT_FAMILY: &str = "sans-serif";

/// Register the embedded font with plotters (idempotent).
pub fn init_fonts() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        // The embedded font is valid TrueType; registration cannot fail for it.
        let _ = plotters::style::register_font(FONT_FAMILY, plotters::style::FontStyle::Normal, FONT);
    });
}
