//! NDARRAY: TYPE u8 (scalar type), DIM u8, SIZE `u16[DIM]`, DATA (`TYPE[Π SIZE]`, row-major,
//! big-endian). Spec: ndarray.md; the scalar types as igtl_ndarray.h numbers them. Every value is
//! held as f64 (exact for every integer type and float32); a complex array's values are its
//! (real, imaginary) pairs.

use crate::error::{DecodeError, EncodeError};
use crate::wire::Reader;

/// The scalar types NDARRAY carries (igtl_ndarray.h `IGTL_NDARRAY_STYPE_TYPE_*`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ScalarType {
    Int8 = 2,
    Uint8 = 3,
    Int16 = 4,
    Uint16 = 5,
    Int32 = 6,
    Uint32 = 7,
    Float32 = 10,
    Float64 = 11,
    /// Two float64 per element (real, imaginary).
    Complex = 13,
}

impl ScalarType {
    pub fn from_code(code: u8) -> Option<Self> {
        use ScalarType::*;
        Some(match code {
            2 => Int8,
            3 => Uint8,
            4 => Int16,
            5 => Uint16,
            6 => Int32,
            7 => Uint32,
            10 => Float32,
            11 => Float64,
            13 => Complex,
            _ => return None,
        })
    }

    /// The spec's name of the type.
    pub fn name(self) -> &'static str {
        use ScalarType::*;
        match self {
            Int8 => "int8",
            Uint8 => "uint8",
            Int16 => "int16",
            Uint16 => "uint16",
            Int32 => "int32",
            Uint32 => "uint32",
            Float32 => "float32",
            Float64 => "float64",
            Complex => "complex",
        }
    }

    /// Bytes per element on the wire.
    pub fn element_size(self) -> usize {
        use ScalarType::*;
        match self {
            Int8 | Uint8 => 1,
            Int16 | Uint16 => 2,
            Int32 | Uint32 | Float32 => 4,
            Float64 => 8,
            Complex => 16,
        }
    }

    /// The range of an integer type (`None` for the floating ones).
    fn integer_range(self) -> Option<(f64, f64)> {
        use ScalarType::*;
        match self {
            Int8 => Some((i8::MIN as f64, i8::MAX as f64)),
            Uint8 => Some((0.0, u8::MAX as f64)),
            Int16 => Some((i16::MIN as f64, i16::MAX as f64)),
            Uint16 => Some((0.0, u16::MAX as f64)),
            Int32 => Some((i32::MIN as f64, i32::MAX as f64)),
            Uint32 => Some((0.0, u32::MAX as f64)),
            Float32 | Float64 | Complex => None,
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct NdArray {
    pub scalar_type: ScalarType,
    /// The array's shape (at most 255 dimensions of at most 65 535).
    pub size: Vec<u16>,
    /// Π size values (2 × Π size for `Complex`), row-major.
    pub data: Vec<f64>,
}

impl NdArray {
    /// A 1-D float64 array of `values`.
    pub fn vector(values: &[f64]) -> Result<Self, EncodeError> {
        let n = u16::try_from(values.len()).map_err(|_| EncodeError::TooLarge { field: "NDARRAY SIZE", len: values.len() as u64, max: u16::MAX as u64 })?;
        Ok(NdArray { scalar_type: ScalarType::Float64, size: vec![n], data: values.to_vec() })
    }

    /// Number of elements, Π size.
    pub fn elements(&self) -> usize {
        self.size.iter().fold(1usize, |n, &s| n.saturating_mul(s as usize))
    }

    /// The values if the array is a vector (every dimension but one of size 1, or a single
    /// element) of a real type; `None` for a matrix or a complex array.
    pub fn as_vector(&self) -> Option<&[f64]> {
        let long = self.size.iter().filter(|&&s| s != 1).count();
        (self.scalar_type != ScalarType::Complex && long <= 1).then_some(&self.data[..])
    }

    pub(crate) fn encode(&self, out: &mut Vec<u8>) -> Result<(), EncodeError> {
        let dim = u8::try_from(self.size.len()).map_err(|_| EncodeError::TooLarge { field: "NDARRAY DIM", len: self.size.len() as u64, max: u8::MAX as u64 })?;
        let per = if self.scalar_type == ScalarType::Complex { 2 } else { 1 };
        if self.data.len() != per * self.elements() {
            return Err(EncodeError::NdArrayShape { size: self.size.clone(), expected: per * self.elements(), got: self.data.len() });
        }
        if let Some((lo, hi)) = self.scalar_type.integer_range() {
            if let Some(&v) = self.data.iter().find(|v| !(v.fract() == 0.0 && **v >= lo && **v <= hi)) {
                return Err(EncodeError::NotRepresentable { field: "NDARRAY DATA", value: v.to_string(), as_type: self.scalar_type.name() });
            }
        }
        out.push(self.scalar_type as u8);
        out.push(dim);
        self.size.iter().for_each(|s| out.extend_from_slice(&s.to_be_bytes()));
        for &v in &self.data {
            use ScalarType::*;
            match self.scalar_type {
                Int8 => out.extend_from_slice(&(v as i8).to_be_bytes()),
                Uint8 => out.push(v as u8),
                Int16 => out.extend_from_slice(&(v as i16).to_be_bytes()),
                Uint16 => out.extend_from_slice(&(v as u16).to_be_bytes()),
                Int32 => out.extend_from_slice(&(v as i32).to_be_bytes()),
                Uint32 => out.extend_from_slice(&(v as u32).to_be_bytes()),
                Float32 => out.extend_from_slice(&(v as f32).to_be_bytes()),
                Float64 | Complex => out.extend_from_slice(&v.to_be_bytes()),
            }
        }
        Ok(())
    }

    pub(crate) fn decode(content: &[u8]) -> Result<Self, DecodeError> {
        let mut r = Reader::new(content);
        let code = r.u8("TYPE")?;
        let scalar_type = ScalarType::from_code(code).ok_or(DecodeError::NdArrayType { code })?;
        let dim = r.u8("DIM")?;
        let size = (0..dim).map(|_| r.u16("SIZE")).collect::<Result<Vec<_>, _>>()?;
        // Saturating: 255 dimensions of 65 535 overflow any integer; such a declared size can
        // only fail the length check.
        let elements = size.iter().fold(1usize, |n, &s| n.saturating_mul(s as usize));
        let expected = (2 + 2 * dim as usize).saturating_add(elements.saturating_mul(scalar_type.element_size()));
        if content.len() != expected {
            return Err(DecodeError::NdArrayLength { dim, elements, expected, actual: content.len() });
        }
        let per = if scalar_type == ScalarType::Complex { 2 } else { 1 };
        let data = (0..per * elements)
            .map(|_| {
                use ScalarType::*;
                Ok(match scalar_type {
                    Int8 => r.u8("DATA")? as i8 as f64,
                    Uint8 => r.u8("DATA")? as f64,
                    Int16 => r.u16("DATA")? as i16 as f64,
                    Uint16 => r.u16("DATA")? as f64,
                    Int32 => r.u32("DATA")? as i32 as f64,
                    Uint32 => r.u32("DATA")? as f64,
                    Float32 => r.f32("DATA")?,
                    Float64 | Complex => r.f64("DATA")?,
                })
            })
            .collect::<Result<_, DecodeError>>()?;
        Ok(NdArray { scalar_type, size, data })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_scalar_type_round_trips_and_lengths_are_checked() {
        for (t, v) in [
            (ScalarType::Int8, vec![-128.0, 0.0, 127.0, 5.0]),
            (ScalarType::Uint8, vec![0.0, 255.0, 1.0, 2.0]),
            (ScalarType::Int16, vec![-32768.0, 32767.0, -1.0, 7.0]),
            (ScalarType::Uint16, vec![0.0, 65535.0, 3.0, 4.0]),
            (ScalarType::Int32, vec![-2147483648.0, 2147483647.0, 0.0, 9.0]),
            (ScalarType::Uint32, vec![0.0, 4294967295.0, 1.0, 2.0]),
            (ScalarType::Float32, vec![0.5, -1.25, 2f64.powi(100), 3.0]),
            (ScalarType::Float64, vec![0.1, -3.0, 1e300, f64::MIN_POSITIVE]),
        ] {
            let a = NdArray { scalar_type: t, size: vec![2, 2], data: v };
            let mut out = Vec::new();
            a.encode(&mut out).unwrap();
            assert_eq!(out.len(), 2 + 4 + 4 * t.element_size(), "{t:?}");
            assert_eq!((out[0], out[1]), (t as u8, 2));
            assert_eq!(NdArray::decode(&out).unwrap(), a, "{t:?}");
            assert!(matches!(NdArray::decode(&out[..out.len() - 1]), Err(DecodeError::NdArrayLength { .. })));
            assert!(a.as_vector().is_none(), "2 × 2 is not a vector");
        }
        let c = NdArray { scalar_type: ScalarType::Complex, size: vec![2], data: vec![1.0, -1.0, 0.5, 2.0] };
        let mut out = Vec::new();
        c.encode(&mut out).unwrap();
        assert_eq!(out.len(), 2 + 2 + 32);
        assert_eq!(NdArray::decode(&out).unwrap(), c);
        assert!(c.as_vector().is_none(), "complex values are not ranges");
        // Big-endian on the wire: uint16 SIZE, then int16 DATA.
        let mut out = Vec::new();
        NdArray { scalar_type: ScalarType::Int16, size: vec![1], data: vec![-2.0] }.encode(&mut out).unwrap();
        assert_eq!(out, [4, 1, 0, 1, 0xFF, 0xFE]);
    }

    #[test]
    fn unknown_types_values_that_do_not_fit_and_vectors() {
        assert_eq!(NdArray::decode(&[12, 1, 0, 1, 0]), Err(DecodeError::NdArrayType { code: 12 }));
        assert!(NdArray::decode(&[11, 2, 0]).is_err(), "SIZE cut short");
        // 255 dimensions of 65 535 elements: no overflow, a length error.
        let mut huge = vec![11, 255];
        huge.extend(std::iter::repeat_n(0xFF, 510));
        assert!(matches!(NdArray::decode(&huge), Err(DecodeError::NdArrayLength { elements: usize::MAX, .. })));
        let bad = NdArray { scalar_type: ScalarType::Uint8, size: vec![2], data: vec![1.0, 256.0] };
        assert!(matches!(bad.encode(&mut Vec::new()), Err(EncodeError::NotRepresentable { .. })));
        let frac = NdArray { scalar_type: ScalarType::Int32, size: vec![1], data: vec![0.5] };
        assert!(frac.encode(&mut Vec::new()).is_err());
        let short = NdArray { scalar_type: ScalarType::Float64, size: vec![3], data: vec![1.0] };
        assert!(short.encode(&mut Vec::new()).is_err());
        let v = NdArray::vector(&[1.0, 2.0, 3.0]).unwrap();
        assert_eq!(v.as_vector(), Some(&[1.0, 2.0, 3.0][..]));
        let column = NdArray { scalar_type: ScalarType::Float32, size: vec![3, 1], data: vec![1.0, 2.0, 3.0] };
        assert_eq!(column.as_vector(), Some(&[1.0, 2.0, 3.0][..]));
        // An empty array (a dimension of 0) is a valid message with no values.
        let empty = NdArray { scalar_type: ScalarType::Float64, size: vec![0], data: vec![] };
        let mut out = Vec::new();
        empty.encode(&mut out).unwrap();
        assert_eq!(NdArray::decode(&out).unwrap(), empty);
    }
}
