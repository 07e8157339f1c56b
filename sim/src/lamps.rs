//! The six ceiling lamps of the cell (the paper's Fig. 9) and which are on.

use std::fmt;
use std::str::FromStr;

/// Number of ceiling lamps.
pub const LAMP_COUNT: usize = 6;

/// Lamp positions, mm, robot base frame: two rows of three, 1.6 m above
/// the table. Lamp 1 (index 0) is the one left on in the `darker`
/// condition: behind the robot, to its left, so the light comes from one
/// side.
pub const LAMP_POSITIONS_MM: [[f32; 3]; LAMP_COUNT] = [
    [-150.0, 500.0, 1600.0],
    [300.0, 500.0, 1600.0],
    [750.0, 500.0, 1600.0],
    [-150.0, -500.0, 1600.0],
    [300.0, -500.0, 1600.0],
    [750.0, -500.0, 1600.0],
];

/// Intensity of each lamp (0: off, 1: nominal).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Lamps([f32; LAMP_COUNT]);

impl Lamps {
    /// The paper's teaching condition: all six lamps on.
    pub fn original() -> Lamps {
        Lamps([1.0; LAMP_COUNT])
    }

    /// The paper's darker condition: only lamp 1 on.
    pub fn darker() -> Lamps {
        let mut intensities = [0.0; LAMP_COUNT];
        intensities[0] = 1.0;
        Lamps(intensities)
    }

    /// Explicit intensities, lamp 1 first; negative values count as off.
    pub fn new(intensities: [f32; LAMP_COUNT]) -> Lamps {
        Lamps(intensities.map(|value| value.max(0.0)))
    }

    /// Intensity of each lamp.
    pub fn intensities(&self) -> [f32; LAMP_COUNT] {
        self.0
    }
}

/// Why a lamp setting does not parse.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LampsError {
    #[error(
        "bad lamp setting {0:?}: use original, darker, or a list of lamp numbers 1-6 each optionally with =INTENSITY, e.g. 1,3,5 or 1=0.5,2"
    )]
    Malformed(String),
    // "1,1,1" is lamp 1 alone (the darker condition), not three lamps:
    // refused rather than guessed at.
    #[error(
        "lamp setting {text:?} names lamp {lamp} more than once: list each lamp once, e.g. 1,3,5 (or 1=0.5 for a dimmer lamp 1)"
    )]
    Repeated { text: String, lamp: usize },
}

impl FromStr for Lamps {
    type Err = LampsError;

    fn from_str(text: &str) -> Result<Lamps, LampsError> {
        match text.trim() {
            "original" => return Ok(Lamps::original()),
            "darker" => return Ok(Lamps::darker()),
            _ => {}
        }
        let error = || LampsError::Malformed(text.to_owned());
        let mut intensities = [0.0; LAMP_COUNT];
        let mut listed = [false; LAMP_COUNT];
        for item in text.split(',') {
            let (lamp, intensity) = match item.split_once('=') {
                Some((lamp, intensity)) => {
                    (lamp, intensity.trim().parse::<f32>().map_err(|_| error())?)
                }
                None => (item, 1.0),
            };
            let lamp: usize = lamp.trim().parse().map_err(|_| error())?;
            if !((1..=LAMP_COUNT).contains(&lamp) && intensity.is_finite() && intensity >= 0.0) {
                return Err(error());
            }
            if std::mem::replace(&mut listed[lamp - 1], true) {
                return Err(LampsError::Repeated {
                    text: text.to_owned(),
                    lamp,
                });
            }
            intensities[lamp - 1] = intensity;
        }
        Ok(Lamps(intensities))
    }
}

impl fmt::Display for Lamps {
    fn fmt(&self, formatter: &mut fmt::Formatter<'_>) -> fmt::Result {
        if *self == Lamps::original() {
            return formatter.write_str("original");
        }
        if *self == Lamps::darker() {
            return formatter.write_str("darker");
        }
        let on: Vec<String> = self
            .0
            .iter()
            .enumerate()
            .filter(|(_, value)| **value > 0.0)
            .map(|(index, value)| format!("{}={value}", index + 1))
            .collect();
        formatter.write_str(&on.join(","))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_named_and_listed_settings() {
        assert_eq!("original".parse::<Lamps>().unwrap(), Lamps::original());
        assert_eq!("darker".parse::<Lamps>().unwrap(), Lamps::darker());
        assert_eq!("1".parse::<Lamps>().unwrap(), Lamps::darker());
        let listed: Lamps = "2,4=0.5".parse().unwrap();
        assert_eq!(listed.intensities(), [0.0, 1.0, 0.0, 0.5, 0.0, 0.0]);
        assert_eq!(listed.to_string().parse::<Lamps>().unwrap(), listed);
        for bad in ["", "7", "0", "1=x", "1=-1", "dark"] {
            let error = bad.parse::<Lamps>().unwrap_err();
            assert!(error.to_string().contains("original, darker"), "{bad}");
        }
        for repeated in ["1,1,1", "2,3,2=0.5"] {
            let error = repeated.parse::<Lamps>().unwrap_err();
            assert!(matches!(error, LampsError::Repeated { .. }), "{error}");
            assert!(error.to_string().contains("more than once"), "{error}");
        }
    }
}
