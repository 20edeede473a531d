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

impl Sensor {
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
}
