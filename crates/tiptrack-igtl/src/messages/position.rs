//! POSITION: X Y Z (mm) then quaternion OX OY OZ W, float32. Spec: position.md (28 bytes); the
//! C++ library also packs 12 bytes (position only) and 24 bytes (OX OY OZ, W implied by unit
//! norm), and so do we on receive.

use crate::error::DecodeError;
use crate::wire::{put_f32, Reader};

/// Which of the three wire sizes a POSITION uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum PositionForm {
    /// 12 bytes: X Y Z; the quaternion is identity.
    PositionOnly,
    /// 24 bytes: X Y Z OX OY OZ; W = sqrt(1 - OX² - OY² - OZ²) (≥ 0).
    Quaternion3,
    /// 28 bytes, the spec's layout.
    #[default]
    Full,
}

impl PositionForm {
    pub fn size(self) -> usize {
        match self {
            PositionForm::PositionOnly => 12,
            PositionForm::Quaternion3 => 24,
            PositionForm::Full => 28,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Position {
    /// X Y Z in mm.
    pub position: [f64; 3],
    /// (x, y, z, w), scalar last as on the wire.
    pub quaternion: [f64; 4],
    /// Wire size to write; set from the received size on decode.
    pub form: PositionForm,
}

impl Position {
    pub fn new(position: [f64; 3], quaternion: [f64; 4]) -> Self {
        Position { position, quaternion, form: PositionForm::Full }
    }

    pub(crate) fn encode(&self, out: &mut Vec<u8>) {
        self.position.iter().for_each(|&v| put_f32(out, v));
        let n = match self.form {
            PositionForm::PositionOnly => 0,
            PositionForm::Quaternion3 => 3,
            PositionForm::Full => 4,
        };
        self.quaternion[..n].iter().for_each(|&v| put_f32(out, v));
    }

    pub(crate) fn decode(content: &[u8]) -> Result<Self, DecodeError> {
        let form = match content.len() {
            12 => PositionForm::PositionOnly,
            24 => PositionForm::Quaternion3,
            28 => PositionForm::Full,
            actual => return Err(DecodeError::PositionSize { actual }),
        };
        let mut r = Reader::new(content);
        let mut p = Position::new([0.0; 3], [0.0, 0.0, 0.0, 1.0]);
        p.form = form;
        for v in p.position.iter_mut() {
            *v = r.f32("POSITION")?;
        }
        match form {
            PositionForm::PositionOnly => {}
            PositionForm::Quaternion3 => {
                for v in p.quaternion[..3].iter_mut() {
                    *v = r.f32("QUATERNION")?;
                }
                let q = &p.quaternion;
                // Computed in f32 like the wire values, clamped so a slightly-too-long vector
                // gives W = 0 instead of NaN.
                p.quaternion[3] = ((1.0 - q[0] * q[0] - q[1] * q[1] - q[2] * q[2]).max(0.0) as f32).sqrt() as f64;
            }
            PositionForm::Full => {
                for v in p.quaternion.iter_mut() {
                    *v = r.f32("QUATERNION")?;
                }
            }
        }
        Ok(p)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn all_three_sizes() {
        let p = Position::new([1.0, 2.0, 3.0], [0.0, 0.6, 0.0, 0.8]);
        for form in [PositionForm::PositionOnly, PositionForm::Quaternion3, PositionForm::Full] {
            let mut out = Vec::new();
            Position { form, ..p }.encode(&mut out);
            assert_eq!(out.len(), form.size());
            let d = Position::decode(&out).unwrap();
            assert_eq!(d.form, form);
            assert_eq!(d.position, p.position);
            if form == PositionForm::PositionOnly {
                assert_eq!(d.quaternion, [0.0, 0.0, 0.0, 1.0]);
            } else {
                assert!((d.quaternion[3] - 0.8).abs() < 1e-6 && (d.quaternion[1] - 0.6).abs() < 1e-7);
            }
        }
        assert_eq!(Position::decode(&[0; 16]), Err(DecodeError::PositionSize { actual: 16 }));
    }
}
