//! TRANSFORM: 12 float32, the upper 3×4 of a 4×4 matrix in column-major order
//! (R11 R21 R31 R12 R22 R32 R13 R23 R33 TX TY TZ), translation in mm. Spec: transform.md.

use crate::error::DecodeError;
use crate::wire::{put_f32, Reader};

/// Content size of TRANSFORM, and of the matrix inside each TDATA element.
pub const TRANSFORM_SIZE: usize = 48;

/// A homogeneous transform as a row-major 4×4 matrix, `matrix[row][col]`.
///
/// Only the upper 3×4 is on the wire: decoding yields a bottom row of `[0, 0, 0, 1]` and encoding
/// ignores the bottom row. Values are float32 on the wire: decoding is exact, encoding rounds.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Transform {
    pub matrix: [[f64; 4]; 4],
}

impl Transform {
    pub const IDENTITY: Transform = Transform { matrix: IDENTITY };

    pub fn new(matrix: [[f64; 4]; 4]) -> Self {
        Transform { matrix }
    }

    pub(crate) fn encode(&self, out: &mut Vec<u8>) {
        put_matrix(out, &self.matrix);
    }

    pub(crate) fn decode(content: &[u8]) -> Result<Self, DecodeError> {
        if content.len() != TRANSFORM_SIZE {
            return Err(DecodeError::ContentSize {
                type_name: "TRANSFORM",
                expected: TRANSFORM_SIZE,
                actual: content.len(),
            });
        }
        Ok(Transform { matrix: read_matrix(&mut Reader::new(content))? })
    }
}

impl Default for Transform {
    fn default() -> Self {
        Self::IDENTITY
    }
}

const IDENTITY: [[f64; 4]; 4] =
    [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]];

/// Column-major upper 3×4, shared with TDATA.
pub(crate) fn put_matrix(out: &mut Vec<u8>, m: &[[f64; 4]; 4]) {
    for col in 0..4 {
        for row in m.iter().take(3) {
            put_f32(out, row[col]);
        }
    }
}

pub(crate) fn read_matrix(r: &mut Reader<'_>) -> Result<[[f64; 4]; 4], DecodeError> {
    let mut m = IDENTITY;
    for col in 0..4 {
        for row in m.iter_mut().take(3) {
            row[col] = r.f32("MATRIX")?;
        }
    }
    Ok(m)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn column_major_on_the_wire() {
        let mut m = IDENTITY;
        m[0][3] = 10.0; // TX
        m[1][0] = 2.0; // R21
        let mut out = Vec::new();
        Transform::new(m).encode(&mut out);
        let vals: Vec<f32> = out.chunks(4).map(|c| f32::from_be_bytes([c[0], c[1], c[2], c[3]])).collect();
        assert_eq!(vals, [1.0, 2.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 10.0, 0.0, 0.0]);
        assert_eq!(Transform::decode(&out).unwrap().matrix, m);
        assert!(matches!(
            Transform::decode(&out[..47]),
            Err(DecodeError::ContentSize { expected: 48, actual: 47, .. })
        ));
    }
}
