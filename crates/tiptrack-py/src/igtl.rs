//! The project's OpenIGTLink codec for Python: a byte stream in, decoded messages out. The
//! display (`tiptrack serve --web`) reads the service as one more loopback client through it,
//! so the page sees exactly what Slicer sees and the estimator never waits for a browser.

use numpy::{PyArray1, PyArrayMethods};
use pyo3::prelude::*;
use pyo3::types::PyBytes;
use tiptrack_igtl::{Content, FrameDecoder, Message};

use crate::errors::InvalidInputError;

/// Incremental decoder of one connection: `push` the bytes as they arrive (any chunking), get
/// back the complete messages as (type, device, timestamp_ns, payload): payload is the 4×4
/// matrix of a TRANSFORM, the text of a STRING, None for other types. A frame that cannot be
/// decoded (bad CRC, wrong size) is counted in `errors` and skipped; a stream that can no
/// longer be split into messages raises InvalidInputError (close the connection).
#[pyclass(module = "tiptrack._tiptrack")]
pub struct IgtlStream {
    decoder: FrameDecoder,
    errors: u64,
}

type Decoded<'py> = (String, String, i64, Bound<'py, PyAny>);

#[pymethods]
impl IgtlStream {
    #[new]
    fn new() -> Self {
        IgtlStream { decoder: FrameDecoder::default(), errors: 0 }
    }

    fn push<'py>(&mut self, py: Python<'py>, data: &Bound<'py, PyBytes>) -> PyResult<Vec<Decoded<'py>>> {
        self.decoder.push(data.as_bytes());
        let mut out = Vec::new();
        loop {
            let frame = match self.decoder.next_frame() {
                Ok(Some(f)) => f,
                Ok(None) => break,
                Err(e) => return Err(InvalidInputError::new_err(format!("OpenIGTLink stream broken: {e}"))),
            };
            let Ok(m) = Message::decode(&frame) else {
                self.errors += 1;
                continue;
            };
            let payload = match &m.content {
                Content::Transform(t) => {
                    let flat: Vec<f64> = t.matrix.iter().flatten().copied().collect();
                    PyArray1::from_vec(py, flat).reshape([4, 4])?.into_any()
                }
                Content::String(s) => match s.as_str() {
                    Some(text) => text.into_pyobject(py)?.into_any(),
                    None => {
                        self.errors += 1;
                        continue;
                    }
                },
                _ => py.None().into_bound(py),
            };
            let type_name = m.type_name().as_str().unwrap_or("?").to_string();
            let device = m.device_name.as_str().unwrap_or("?").to_string();
            let t_ns = if m.timestamp.is_unset() { 0 } else { m.timestamp.to_nanos() };
            out.push((type_name, device, t_ns, payload));
        }
        Ok(out)
    }

    /// Frames skipped because they could not be decoded.
    #[getter]
    fn errors(&self) -> u64 {
        self.errors
    }
}
