//! The words telemetry is made of: which AG mode, which phase, what became of a frame.

use serde::{Deserialize, Serialize};

/// The AG mode (paper section 1.2): the off-axis LIFU imager or the MOS/mIFU guide fibres.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub enum Mode {
    /// The LIFU AG camera.
    #[serde(rename = "LIFU", alias = "lifu")]
    Lifu,
    /// The MOS/mIFU guide fibres.
    #[serde(rename = "MOS", alias = "mos")]
    Mos,
}

impl Mode {
    /// The word telemetry carries ("LIFU", "MOS").
    pub fn as_str(self) -> &'static str {
        match self {
            Mode::Lifu => "LIFU",
            Mode::Mos => "MOS",
        }
    }
}

impl std::fmt::Display for Mode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl std::str::FromStr for Mode {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s.trim().to_ascii_lowercase().as_str() {
            "lifu" => Ok(Mode::Lifu),
            "mos" => Ok(Mode::Mos),
            other => Err(format!("{other:?} is not an AG mode (expected lifu or mos)")),
        }
    }
}

/// Acquisition (offsets until the field is placed) or guiding (corrections to the TCS loop).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Phase {
    /// Acquisition frames (science exposure 0).
    Acquisition,
    /// Guiding frames.
    Guiding,
}

impl Phase {
    /// The word telemetry carries.
    pub fn as_str(self) -> &'static str {
        match self {
            Phase::Acquisition => "acquisition",
            Phase::Guiding => "guiding",
        }
    }
}

/// What became of an AG frame: the solver's verdict in acquisition, the guide loop's in guiding.
/// Serialised in snake case, the words of the telemetry contract.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FrameStatus {
    /// Solved: the field is identified and the error measured.
    Matched,
    /// Stars detected but no significant match with the catalogue.
    NoMatch,
    /// Too few catalogue stars expected to match.
    Sparse,
    /// Two significant but different solutions: the AG refuses to guess.
    Ambiguous,
    /// No usable star on the frame (or in any fibre).
    NoStars,
    /// The frame could not be used (wrong size, astrometry failed, bad input).
    Error,
    /// A guide frame measured and its correction sent.
    Guiding,
    /// A guide frame in which the guide star(s) were not found.
    Lost,
    /// A guide frame whose rotation measurement was more than 4 sigma from the filter's
    /// prediction: the rotation was not used.
    RotOutlier,
    /// A guide frame whose rotation was too poorly determined to use.
    RotDegenerate,
    /// A guide frame with too few stars to measure rotation (translation only).
    RotOff,
    /// A measured error beyond the correction gate: nothing sent.
    RefusedWild,
    /// A word this version does not know (telemetry from elsewhere).
    #[default]
    #[serde(other)]
    Unknown,
}

impl FrameStatus {
    /// The word telemetry carries.
    pub fn as_str(self) -> &'static str {
        match self {
            FrameStatus::Matched => "matched",
            FrameStatus::NoMatch => "no_match",
            FrameStatus::Sparse => "sparse",
            FrameStatus::Ambiguous => "ambiguous",
            FrameStatus::NoStars => "no_stars",
            FrameStatus::Error => "error",
            FrameStatus::Guiding => "guiding",
            FrameStatus::Lost => "lost",
            FrameStatus::RotOutlier => "rot_outlier",
            FrameStatus::RotDegenerate => "rot_degenerate",
            FrameStatus::RotOff => "rot_off",
            FrameStatus::RefusedWild => "refused_wild",
            FrameStatus::Unknown => "unknown",
        }
    }

    /// Whether a guide frame with this status carried a measurement that was used.
    pub fn is_guiding(self) -> bool {
        matches!(
            self,
            FrameStatus::Guiding | FrameStatus::RotOutlier | FrameStatus::RotDegenerate | FrameStatus::RotOff
        )
    }
}

impl std::fmt::Display for FrameStatus {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl std::str::FromStr for FrameStatus {
    type Err = String;
    /// The status a word names; unknown words are an error (reading files uses serde, which
    /// maps them to [`FrameStatus::Unknown`]).
    fn from_str(s: &str) -> Result<Self, String> {
        const ALL: [FrameStatus; 12] = [
            FrameStatus::Matched,
            FrameStatus::NoMatch,
            FrameStatus::Sparse,
            FrameStatus::Ambiguous,
            FrameStatus::NoStars,
            FrameStatus::Error,
            FrameStatus::Guiding,
            FrameStatus::Lost,
            FrameStatus::RotOutlier,
            FrameStatus::RotDegenerate,
            FrameStatus::RotOff,
            FrameStatus::RefusedWild,
        ];
        ALL.into_iter().find(|v| v.as_str() == s).ok_or_else(|| format!("{s:?} is not a frame status"))
    }
}
