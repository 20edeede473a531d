//! SENSOR: LARRAY u8, STATUS u8, UNIT u64 (packed unit, unit.md), DATA `float64[LARRAY]`.
//! Spec: sensordata.md. Content = 10 + 8 · LARRAY.

use crate::error::{DecodeError, EncodeError};
use crate::wire::Reader;

#[derive(Debug, Clone, Default, PartialEq)]
pub struct Sensor {
    pub status: u8,
    /// The spec's 64-bit packed unit (prefix + SI base-unit exponents), passed through as is.
    pub unit: u64,
    /// At most 255 values.
    pub data: Vec<f64>,
}

/// The packed unit of millimetres: prefix milli (0xB, bits 60–63), metre (0x01) to the power 1 in
/// the first of the six unit slots (unit at bits 54–59, exponent at 50–53), as OpenIGTLink's
/// igtl_unit_pack writes it.
pub const UNIT_MM: u64 = (0xB << 60) | (0x01 << 54) | (0x1 << 50);

impl Sensor {
    /// The factor to millimetres of values in this message's unit, if it is a length: metre to
    /// the power 1 (in the first slot, the others empty) with no prefix, milli, centi or micro; 1
    /// for an unset unit (0: the sender says nothing, mm as configured). `None` for anything else.
    pub fn length_to_mm(&self) -> Option<f64> {
        if self.unit == 0 {
            return Some(1.0);
        }
        let prefix = self.unit >> 60;
        let slot0 = (self.unit >> 50) & 0x3FF;
        let rest = self.unit & ((1 << 50) - 1);
        if slot0 != (0x01 << 4 | 0x1) || rest != 0 {
            return None;
        }
        match prefix {
            0x0 => Some(1000.0),
            0xA => Some(10.0),
            0xB => Some(1.0),
            0xC => Some(1e-3),
            _ => None,
        }
    }

    pub(crate) fn encode(&self, out: &mut Vec<u8>) -> Result<(), EncodeError> {
        let n = self.data.len();
        if n > u8::MAX as usize {
            return Err(EncodeError::TooLarge { field: "SENSOR LARRAY", len: n as u64, max: u8::MAX as u64 });
        }
        out.push(n as u8);
        out.push(self.status);
        out.extend_from_slice(&self.unit.to_be_bytes());
        self.data.iter().for_each(|v| out.extend_from_slice(&v.to_be_bytes()));
        Ok(())
    }

    pub(crate) fn decode(content: &[u8]) -> Result<Self, DecodeError> {
        let mut r = Reader::new(content);
        let larray = r.u8("LARRAY")?;
        let status = r.u8("STATUS")?;
        let unit = r.u64("UNIT")?;
        let expected = 10 + 8 * larray as usize;
        if content.len() != expected {
            return Err(DecodeError::SensorLength { larray, expected, actual: content.len() });
        }
        let data = (0..larray).map(|_| r.f64("DATA")).collect::<Result<_, _>>()?;
        Ok(Sensor { status, unit, data })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layout_and_checks() {
        let s = Sensor { status: 1, unit: 0x0102, data: vec![1.5, -2.0, 3.25] };
        let mut out = Vec::new();
        s.encode(&mut out).unwrap();
        assert_eq!(out.len(), 34);
        assert_eq!(&out[..2], &[3, 1]);
        assert_eq!(Sensor::decode(&out).unwrap(), s);
        assert_eq!(Sensor::decode(&out[..33]), Err(DecodeError::SensorLength { larray: 3, expected: 34, actual: 33 }));
        assert!(Sensor::decode(&out[..5]).is_err());
    }

    #[test]
    fn lengths_in_millimetres_metres_or_unset_and_nothing_else() {
        let with = |unit| Sensor { status: 0, unit, data: vec![] }.length_to_mm();
        assert_eq!(with(UNIT_MM), Some(1.0));
        assert_eq!(with(0), Some(1.0));
        assert_eq!(with(UNIT_MM & !(0xF << 60)), Some(1000.0));
        // Seconds (0x03), and metre squared: not a length.
        assert_eq!(with((0xB << 60) | (0x03 << 54) | (0x1 << 50)), None);
        assert_eq!(with((0xB << 60) | (0x01 << 54) | (0x2 << 50)), None);
        // Kilo: not a range we expect; refused rather than guessed.
        assert_eq!(with((0x3 << 60) | (0x01 << 54) | (0x1 << 50)), None);
    }
}
