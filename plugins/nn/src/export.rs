//! Weights-only safetensors files for use outside wmrun (`Policy::export` and
//! `WorldModel::export` of the plugins that use these kernels).
//!
//! An export holds only what acting needs, as f32 tensors under their parameter names, and
//! says how to use them in the file's metadata header (`__metadata__`, strings only):
//! `format` ([`FORMAT`]), `plugin` (the plugin's name) and `architecture` (JSON text). Any
//! safetensors reader (Python's `safetensors`, candle, PyTorch) reads it.

use candle_core::{DType, Tensor};
use std::collections::HashMap;

/// The `format` of every export's metadata header.
pub const FORMAT: &str = "wmrun-export-v1";

/// Serialises `tensors` (converted to f32, little-endian) with the metadata header above.
pub fn safetensors_bytes(tensors: &[(String, Tensor)], plugin: &str, architecture: &str) -> Result<Vec<u8>, String> {
    let mut data: Vec<(String, Vec<usize>, Vec<u8>)> = Vec::with_capacity(tensors.len());
    for (name, t) in tensors {
        if data.iter().any(|(n, _, _)| n == name) {
            return Err(format!("two tensors are called {name}"));
        }
        let t = t.to_dtype(DType::F32).map_err(|e| format!("{name}: {e}"))?;
        let values = t
            .flatten_all()
            .and_then(|t| t.to_vec1::<f32>())
            .map_err(|e| format!("{name}: {e}"))?;
        if let Some(bad) = values.iter().find(|v| !v.is_finite()) {
            return Err(format!(
                "{name} holds {bad}: a model with non-finite weights cannot be exported"
            ));
        }
        let bytes = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        data.push((name.clone(), t.dims().to_vec(), bytes));
    }
    let views = data
        .iter()
        .map(|(n, shape, b)| {
            safetensors::tensor::TensorView::new(safetensors::Dtype::F32, shape.clone(), b)
                .map(|v| (n.clone(), v))
                .map_err(|e| format!("{n}: {e}"))
        })
        .collect::<Result<Vec<_>, String>>()?;
    let metadata = HashMap::from([
        ("format".to_string(), FORMAT.to_string()),
        ("plugin".to_string(), plugin.to_string()),
        ("architecture".to_string(), architecture.to_string()),
    ]);
    safetensors::tensor::serialize(views, Some(metadata)).map_err(|e| e.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn exports_read_back_with_their_header() {
        let w = Tensor::from_vec(vec![1f32, 2.0, 3.0, 4.0, 5.0, 6.0], (2, 3), &Device::Cpu).unwrap();
        let bytes = safetensors_bytes(&[("layer.weight".into(), w)], "test", "{\"a\":1}").unwrap();
        let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
        let header = meta.metadata().clone().unwrap();
        assert_eq!(header["format"], FORMAT);
        assert_eq!(header["architecture"], "{\"a\":1}");
        let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
        let t = st.tensor("layer.weight").unwrap();
        assert_eq!(t.shape(), &[2, 3]);
        assert_eq!(&t.data()[4..8], &2f32.to_le_bytes());
        let nan = Tensor::from_vec(vec![f32::NAN], 1, &Device::Cpu).unwrap();
        assert!(
            safetensors_bytes(&[("x".into(), nan)], "test", "{}")
                .unwrap_err()
                .contains("NaN")
        );
        let one = Tensor::from_vec(vec![1f32], 1, &Device::Cpu).unwrap();
        let twice = [("x".to_string(), one.clone()), ("x".to_string(), one)];
        assert!(
            safetensors_bytes(&twice, "test", "{}")
                .unwrap_err()
                .contains("two tensors")
        );
    }
}
