//! TDATA and QTDATA: one element per visible tool. Spec: trackingdata.md, qtrackingdata.md.
//! TDATA element (70 B): NAME `char[20]`, TYPE u8, reserved u8, MATRIX `float32[12]` (as TRANSFORM).
//! QTDATA element (50 B): NAME `char[20]`, TYPE u8, reserved u8, POSITION `float32[3]`,
//! QUATERNION `float32[4]` (x, y, z, w).

use super::transform::{put_matrix, read_matrix};
use crate::error::DecodeError;
use crate::fixed_str::ToolName;
use crate::wire::{put_f32, Reader};

pub const TDATA_ELEMENT_SIZE: usize = 70;
pub const QTDATA_ELEMENT_SIZE: usize = 50;

/// Values of an element's TYPE byte.
pub mod tool_type {
    pub const TRACKER: u8 = 1;
    /// Regular 6-DOF instrument.
    pub const INSTRUMENT_6D: u8 = 2;
    /// Only the tip is defined.
    pub const INSTRUMENT_3D: u8 = 3;
    /// Tip and handle, no normal vector.
    pub const INSTRUMENT_5D: u8 = 4;
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TDataElement {
    pub name: ToolName,
    /// See [`tool_type`]; other values are passed through.
    pub tool_type: u8,
    /// Row-major 4×4; only the upper 3×4 is on the wire (see `Transform`).
    pub matrix: [[f64; 4]; 4],
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct QtDataElement {
    pub name: ToolName,
    pub tool_type: u8,
    pub position: [f64; 3],
    /// (x, y, z, w).
    pub quaternion: [f64; 4],
}

/// Invisible tools are simply absent (spec), so an empty list is valid.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TData {
    pub elements: Vec<TDataElement>,
}

#[derive(Debug, Clone, Default, PartialEq)]
pub struct QtData {
    pub elements: Vec<QtDataElement>,
}

fn put_name_type(out: &mut Vec<u8>, name: &ToolName, tool_type: u8) {
    out.extend_from_slice(&name.to_wire());
    out.push(tool_type);
    out.push(0); // reserved
}

fn read_name_type(r: &mut Reader<'_>) -> Result<(ToolName, u8), DecodeError> {
    let name = ToolName::from_wire(&r.array("NAME")?);
    let tool_type = r.u8("TYPE")?;
    r.u8("reserved")?;
    Ok((name, tool_type))
}

fn check_multiple(type_name: &'static str, content: &[u8], element: usize) -> Result<usize, DecodeError> {
    if content.len() % element != 0 {
        return Err(DecodeError::ContentNotMultiple { type_name, element, actual: content.len() });
    }
    Ok(content.len() / element)
}

impl TData {
    pub(crate) fn encode(&self, out: &mut Vec<u8>) {
        for e in &self.elements {
            put_name_type(out, &e.name, e.tool_type);
            put_matrix(out, &e.matrix);
        }
    }

    pub(crate) fn decode(content: &[u8]) -> Result<Self, DecodeError> {
        let n = check_multiple("TDATA", content, TDATA_ELEMENT_SIZE)?;
        let mut r = Reader::new(content);
        let mut elements = Vec::with_capacity(n);
        for _ in 0..n {
            let (name, tool_type) = read_name_type(&mut r)?;
            elements.push(TDataElement { name, tool_type, matrix: read_matrix(&mut r)? });
        }
        Ok(TData { elements })
    }
}

impl QtData {
    pub(crate) fn encode(&self, out: &mut Vec<u8>) {
        for e in &self.elements {
            put_name_type(out, &e.name, e.tool_type);
            e.position.iter().chain(e.quaternion.iter()).for_each(|&v| put_f32(out, v));
        }
    }

    pub(crate) fn decode(content: &[u8]) -> Result<Self, DecodeError> {
        let n = check_multiple("QTDATA", content, QTDATA_ELEMENT_SIZE)?;
        let mut r = Reader::new(content);
        let mut elements = Vec::with_capacity(n);
        for _ in 0..n {
            let (name, tool_type) = read_name_type(&mut r)?;
            let mut position = [0.0; 3];
            for v in position.iter_mut() {
                *v = r.f32("POSITION")?;
            }
            let mut quaternion = [0.0; 4];
            for v in quaternion.iter_mut() {
                *v = r.f32("QUATERNION")?;
            }
            elements.push(QtDataElement { name, tool_type, position, quaternion });
        }
        Ok(QtData { elements })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn element_sizes() {
        let name = ToolName::new("Stylus").unwrap();
        let t = TData {
            elements: vec![
                TDataElement {
                    name,
                    tool_type: tool_type::INSTRUMENT_6D,
                    matrix: crate::Transform::IDENTITY.matrix
                };
                2
            ],
        };
        let mut out = Vec::new();
        t.encode(&mut out);
        assert_eq!(out.len(), 140);
        assert_eq!(&out[20..22], &[2, 0]);
        assert_eq!(TData::decode(&out).unwrap(), t);
        assert!(matches!(
            TData::decode(&out[..69]),
            Err(DecodeError::ContentNotMultiple { element: 70, actual: 69, .. })
        ));

        let q = QtData {
            elements: vec![QtDataElement {
                name,
                tool_type: 3,
                position: [1.0, 2.0, 3.0],
                quaternion: [0.0, 0.0, 0.0, 1.0],
            }],
        };
        let mut out = Vec::new();
        q.encode(&mut out);
        assert_eq!(out.len(), 50);
        assert_eq!(QtData::decode(&out).unwrap(), q);
    }
}
