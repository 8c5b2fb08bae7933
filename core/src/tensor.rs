//! Tensors that cross interfaces: a shape plus typed, contiguous, row-major data.
//!
//! Batches are batch-first: a batch of `B` observations of shape `[96, 96, 3]` has shape
//! `[B, 96, 96, 3]`. Owned data lives in [`Tensor`]; [`TensorView`] and [`TensorViewMut`]
//! borrow it (or, at the C ABI, host memory) without copying.

use crate::{Error, Result};
use serde::{Deserialize, Serialize};

/// Element type of a tensor.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DType {
    /// Unsigned bytes, for pixels.
    U8,
    /// 32-bit floats, for features, continuous actions and most vectors.
    F32,
    /// 64-bit signed integers, for discrete actions.
    I64,
}

impl DType {
    /// Size of one element in bytes.
    pub fn size(self) -> usize {
        match self {
            DType::U8 => 1,
            DType::F32 => 4,
            DType::I64 => 8,
        }
    }

    /// The C ABI code (`WMRUN_DTYPE_*`).
    pub fn code(self) -> u32 {
        match self {
            DType::U8 => 0,
            DType::F32 => 1,
            DType::I64 => 2,
        }
    }

    /// Inverse of [`DType::code`].
    pub fn from_code(code: u32) -> Result<Self> {
        match code {
            0 => Ok(DType::U8),
            1 => Ok(DType::F32),
            2 => Ok(DType::I64),
            c => Err(Error::Shape(format!(
                "unknown dtype code {c} (expected 0=u8, 1=f32, 2=i64)"
            ))),
        }
    }

    /// The lower-case name (`u8`, `f32`, `i64`).
    pub fn name(self) -> &'static str {
        match self {
            DType::U8 => "u8",
            DType::F32 => "f32",
            DType::I64 => "i64",
        }
    }
}

impl std::fmt::Display for DType {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Owned, typed element storage.
#[derive(Clone, Debug, PartialEq)]
pub enum Data {
    /// Bytes.
    U8(Vec<u8>),
    /// Floats.
    F32(Vec<f32>),
    /// Integers.
    I64(Vec<i64>),
}

/// Borrowed, typed element storage.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum DataRef<'a> {
    /// Bytes.
    U8(&'a [u8]),
    /// Floats.
    F32(&'a [f32]),
    /// Integers.
    I64(&'a [i64]),
}

/// Mutably borrowed, typed element storage.
#[derive(Debug)]
pub enum DataMut<'a> {
    /// Bytes.
    U8(&'a mut [u8]),
    /// Floats.
    F32(&'a mut [f32]),
    /// Integers.
    I64(&'a mut [i64]),
}

/// Number of elements of a shape (1 for a scalar, `[]`).
pub fn numel(shape: &[usize]) -> usize {
    shape.iter().product()
}

/// An owned tensor: shape plus contiguous row-major data.
#[derive(Clone, Debug, PartialEq)]
pub struct Tensor {
    shape: Vec<usize>,
    data: Data,
}

impl Tensor {
    /// A tensor of zeros.
    pub fn zeros(dtype: DType, shape: &[usize]) -> Self {
        let n = numel(shape);
        let data = match dtype {
            DType::U8 => Data::U8(vec![0; n]),
            DType::F32 => Data::F32(vec![0.0; n]),
            DType::I64 => Data::I64(vec![0; n]),
        };
        Tensor {
            shape: shape.to_vec(),
            data,
        }
    }

    /// Builds a tensor, checking that `data` has as many elements as `shape` says.
    pub fn new(shape: &[usize], data: Data) -> Result<Self> {
        let len = match &data {
            Data::U8(v) => v.len(),
            Data::F32(v) => v.len(),
            Data::I64(v) => v.len(),
        };
        if len != numel(shape) {
            return Err(Error::Shape(format!(
                "shape {shape:?} has {} elements but {len} were given",
                numel(shape)
            )));
        }
        Ok(Tensor {
            shape: shape.to_vec(),
            data,
        })
    }

    /// A `u8` tensor.
    pub fn from_u8(shape: &[usize], v: Vec<u8>) -> Result<Self> {
        Self::new(shape, Data::U8(v))
    }

    /// An `f32` tensor.
    pub fn from_f32(shape: &[usize], v: Vec<f32>) -> Result<Self> {
        Self::new(shape, Data::F32(v))
    }

    /// An `i64` tensor.
    pub fn from_i64(shape: &[usize], v: Vec<i64>) -> Result<Self> {
        Self::new(shape, Data::I64(v))
    }

    /// A 1-D `f32` tensor.
    pub fn vector(v: Vec<f32>) -> Self {
        Tensor {
            shape: vec![v.len()],
            data: Data::F32(v),
        }
    }

    /// A scalar (`shape == []`) `i64` tensor, the form of a `Discrete` action.
    pub fn scalar_i64(v: i64) -> Self {
        Tensor {
            shape: vec![],
            data: Data::I64(vec![v]),
        }
    }

    /// Shape.
    pub fn shape(&self) -> &[usize] {
        &self.shape
    }

    /// Element type.
    pub fn dtype(&self) -> DType {
        self.view().dtype()
    }

    /// Number of elements.
    pub fn numel(&self) -> usize {
        numel(&self.shape)
    }

    /// The owned data.
    pub fn data(&self) -> &Data {
        &self.data
    }

    /// Consumes the tensor, returning its data.
    pub fn into_data(self) -> Data {
        self.data
    }

    /// Borrowed view.
    pub fn view(&self) -> TensorView<'_> {
        let data = match &self.data {
            Data::U8(v) => DataRef::U8(v),
            Data::F32(v) => DataRef::F32(v),
            Data::I64(v) => DataRef::I64(v),
        };
        TensorView {
            shape: &self.shape,
            data,
        }
    }

    /// Mutable view.
    pub fn view_mut(&mut self) -> TensorViewMut<'_> {
        let data = match &mut self.data {
            Data::U8(v) => DataMut::U8(v),
            Data::F32(v) => DataMut::F32(v),
            Data::I64(v) => DataMut::I64(v),
        };
        TensorViewMut {
            shape: &self.shape,
            data,
        }
    }

    /// The `u8` elements, or `None` for another dtype.
    pub fn as_u8(&self) -> Option<&[u8]> {
        self.view().as_u8()
    }

    /// The `f32` elements, or `None` for another dtype.
    pub fn as_f32(&self) -> Option<&[f32]> {
        self.view().as_f32()
    }

    /// The `i64` elements, or `None` for another dtype.
    pub fn as_i64(&self) -> Option<&[i64]> {
        self.view().as_i64()
    }

    /// Mutable `f32` elements, or `None` for another dtype.
    pub fn as_f32_mut(&mut self) -> Option<&mut [f32]> {
        match &mut self.data {
            Data::F32(v) => Some(v),
            _ => None,
        }
    }

    /// Changes the shape, keeping the data (the element count must not change).
    pub fn reshape(mut self, shape: &[usize]) -> Result<Self> {
        if numel(shape) != self.numel() {
            return Err(Error::Shape(format!(
                "cannot reshape {:?} ({} elements) to {shape:?}",
                self.shape,
                self.numel()
            )));
        }
        self.shape = shape.to_vec();
        Ok(self)
    }

    /// Stacks equally shaped views along a new leading (batch) axis.
    pub fn stack(items: &[TensorView<'_>]) -> Result<Self> {
        let first = items
            .first()
            .ok_or_else(|| Error::Shape("cannot stack zero tensors".into()))?;
        let mut shape = vec![items.len()];
        shape.extend_from_slice(first.shape());
        let mut out = Tensor::zeros(first.dtype(), &shape);
        for (i, item) in items.iter().enumerate() {
            if item.shape() != first.shape() || item.dtype() != first.dtype() {
                return Err(Error::Shape(format!(
                    "cannot stack a {} {:?} tensor with a {} {:?} one",
                    item.dtype(),
                    item.shape(),
                    first.dtype(),
                    first.shape()
                )));
            }
            out.view_mut().row_mut(i)?.copy_from(*item)?;
        }
        Ok(out)
    }

    /// True when both tensors have the same shape, dtype and bit-identical elements
    /// (floats are compared by their bits, so NaN equals the same NaN).
    pub fn bitwise_eq(&self, other: &Tensor) -> bool {
        self.view().first_difference(other.view()).is_none()
    }
}

/// A borrowed tensor.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TensorView<'a> {
    shape: &'a [usize],
    data: DataRef<'a>,
}

impl<'a> TensorView<'a> {
    /// Builds a view, checking the element count.
    pub fn new(shape: &'a [usize], data: DataRef<'a>) -> Result<Self> {
        let len = data.len();
        if len != numel(shape) {
            return Err(Error::Shape(format!(
                "shape {shape:?} has {} elements but the buffer holds {len}",
                numel(shape)
            )));
        }
        Ok(TensorView { shape, data })
    }

    /// Shape.
    pub fn shape(&self) -> &'a [usize] {
        self.shape
    }

    /// Element type.
    pub fn dtype(&self) -> DType {
        match self.data {
            DataRef::U8(_) => DType::U8,
            DataRef::F32(_) => DType::F32,
            DataRef::I64(_) => DType::I64,
        }
    }

    /// The borrowed data.
    pub fn data(&self) -> DataRef<'a> {
        self.data
    }

    /// Number of elements.
    pub fn numel(&self) -> usize {
        self.data.len()
    }

    /// `u8` elements.
    pub fn as_u8(&self) -> Option<&'a [u8]> {
        match self.data {
            DataRef::U8(v) => Some(v),
            _ => None,
        }
    }

    /// `f32` elements.
    pub fn as_f32(&self) -> Option<&'a [f32]> {
        match self.data {
            DataRef::F32(v) => Some(v),
            _ => None,
        }
    }

    /// `i64` elements.
    pub fn as_i64(&self) -> Option<&'a [i64]> {
        match self.data {
            DataRef::I64(v) => Some(v),
            _ => None,
        }
    }

    /// `f32` elements, or a clear error naming `what` and the dtype that came.
    pub fn expect_f32(&self, what: &str) -> Result<&'a [f32]> {
        self.as_f32()
            .ok_or_else(|| Error::Shape(format!("{what} must be f32, got {}", self.dtype())))
    }

    /// Element `i` converted to `f64`.
    pub fn get_f64(&self, i: usize) -> f64 {
        match self.data {
            DataRef::U8(v) => v[i] as f64,
            DataRef::F32(v) => v[i] as f64,
            DataRef::I64(v) => v[i] as f64,
        }
    }

    /// Row `i` along the leading axis.
    pub fn row(&self, i: usize) -> Result<TensorView<'a>> {
        let (&b, rest) = self
            .shape
            .split_first()
            .ok_or_else(|| Error::Shape("cannot take a row of a scalar".into()))?;
        if i >= b {
            return Err(Error::Shape(format!("row {i} out of range for leading axis {b}")));
        }
        let n = numel(rest);
        let data = match self.data {
            DataRef::U8(v) => DataRef::U8(&v[i * n..(i + 1) * n]),
            DataRef::F32(v) => DataRef::F32(&v[i * n..(i + 1) * n]),
            DataRef::I64(v) => DataRef::I64(&v[i * n..(i + 1) * n]),
        };
        Ok(TensorView { shape: rest, data })
    }

    /// An owned copy.
    pub fn to_tensor(&self) -> Tensor {
        let data = match self.data {
            DataRef::U8(v) => Data::U8(v.to_vec()),
            DataRef::F32(v) => Data::F32(v.to_vec()),
            DataRef::I64(v) => Data::I64(v.to_vec()),
        };
        Tensor {
            shape: self.shape.to_vec(),
            data,
        }
    }

    /// All elements are finite (always true for integer dtypes).
    pub fn all_finite(&self) -> bool {
        match self.data {
            DataRef::F32(v) => v.iter().all(|x| x.is_finite()),
            _ => true,
        }
    }

    /// The first place where two views differ: shape, dtype, or the index and both values of
    /// the first element that is not bit-identical. `None` when they are identical.
    pub fn first_difference(&self, other: TensorView<'_>) -> Option<String> {
        if self.shape != other.shape {
            return Some(format!("shape {:?} vs {:?}", self.shape, other.shape));
        }
        if self.dtype() != other.dtype() {
            return Some(format!("dtype {} vs {}", self.dtype(), other.dtype()));
        }
        let idx = match (self.data, other.data) {
            (DataRef::U8(a), DataRef::U8(b)) => a.iter().zip(b).position(|(x, y)| x != y),
            (DataRef::F32(a), DataRef::F32(b)) => a.iter().zip(b).position(|(x, y)| x.to_bits() != y.to_bits()),
            (DataRef::I64(a), DataRef::I64(b)) => a.iter().zip(b).position(|(x, y)| x != y),
            _ => unreachable!("dtypes were compared above"),
        }?;
        Some(format!(
            "element {idx}: {} vs {}",
            self.get_f64(idx),
            other.get_f64(idx)
        ))
    }
}

impl DataRef<'_> {
    /// Number of elements.
    pub fn len(&self) -> usize {
        match self {
            DataRef::U8(v) => v.len(),
            DataRef::F32(v) => v.len(),
            DataRef::I64(v) => v.len(),
        }
    }

    /// True when there are no elements.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// A mutably borrowed tensor: the buffer a host hands an env to fill.
#[derive(Debug)]
pub struct TensorViewMut<'a> {
    shape: &'a [usize],
    data: DataMut<'a>,
}

impl<'a> TensorViewMut<'a> {
    /// Builds a mutable view, checking the element count.
    pub fn new(shape: &'a [usize], data: DataMut<'a>) -> Result<Self> {
        let len = match &data {
            DataMut::U8(v) => v.len(),
            DataMut::F32(v) => v.len(),
            DataMut::I64(v) => v.len(),
        };
        if len != numel(shape) {
            return Err(Error::Shape(format!(
                "shape {shape:?} has {} elements but the buffer holds {len}",
                numel(shape)
            )));
        }
        Ok(TensorViewMut { shape, data })
    }

    /// Shape.
    pub fn shape(&self) -> &[usize] {
        self.shape
    }

    /// Element type.
    pub fn dtype(&self) -> DType {
        match self.data {
            DataMut::U8(_) => DType::U8,
            DataMut::F32(_) => DType::F32,
            DataMut::I64(_) => DType::I64,
        }
    }

    /// Reborrows as a shorter-lived mutable view.
    pub fn reborrow(&mut self) -> TensorViewMut<'_> {
        let data = match &mut self.data {
            DataMut::U8(v) => DataMut::U8(v),
            DataMut::F32(v) => DataMut::F32(v),
            DataMut::I64(v) => DataMut::I64(v),
        };
        TensorViewMut {
            shape: self.shape,
            data,
        }
    }

    /// Read-only view of the current contents.
    pub fn as_view(&self) -> TensorView<'_> {
        let data = match &self.data {
            DataMut::U8(v) => DataRef::U8(v),
            DataMut::F32(v) => DataRef::F32(v),
            DataMut::I64(v) => DataRef::I64(v),
        };
        TensorView {
            shape: self.shape,
            data,
        }
    }

    /// Mutable `u8` elements.
    pub fn as_u8_mut(&mut self) -> Option<&mut [u8]> {
        match &mut self.data {
            DataMut::U8(v) => Some(v),
            _ => None,
        }
    }

    /// Mutable `f32` elements.
    pub fn as_f32_mut(&mut self) -> Option<&mut [f32]> {
        match &mut self.data {
            DataMut::F32(v) => Some(v),
            _ => None,
        }
    }

    /// Mutable `i64` elements.
    pub fn as_i64_mut(&mut self) -> Option<&mut [i64]> {
        match &mut self.data {
            DataMut::I64(v) => Some(v),
            _ => None,
        }
    }

    /// Writes `values` into an `f32` buffer, failing (instead of panicking) when the buffer has
    /// another dtype or another element count.
    pub fn write_f32(&mut self, values: &[f32]) -> Result<()> {
        let shape = self.shape.to_vec();
        let dtype = self.dtype();
        match self.as_f32_mut() {
            Some(buf) if buf.len() == values.len() => {
                buf.copy_from_slice(values);
                Ok(())
            }
            Some(buf) => Err(Error::Shape(format!(
                "wrote {} f32 values into a buffer of shape {shape:?} ({} elements)",
                values.len(),
                buf.len()
            ))),
            None => Err(Error::Shape(format!("wrote f32 values into a {dtype} buffer"))),
        }
    }

    /// Writes `values` into a `u8` buffer, failing on a dtype or length mismatch.
    pub fn write_u8(&mut self, values: &[u8]) -> Result<()> {
        let shape = self.shape.to_vec();
        let dtype = self.dtype();
        match self.as_u8_mut() {
            Some(buf) if buf.len() == values.len() => {
                buf.copy_from_slice(values);
                Ok(())
            }
            Some(buf) => Err(Error::Shape(format!(
                "wrote {} u8 values into a buffer of shape {shape:?} ({} elements)",
                values.len(),
                buf.len()
            ))),
            None => Err(Error::Shape(format!("wrote u8 values into a {dtype} buffer"))),
        }
    }

    /// Copies `src` in; shape and dtype must match.
    pub fn copy_from(&mut self, src: TensorView<'_>) -> Result<()> {
        if src.shape() != self.shape {
            return Err(Error::Shape(format!(
                "cannot copy a {:?} tensor into a {:?} buffer",
                src.shape(),
                self.shape
            )));
        }
        match (&mut self.data, src.data()) {
            (DataMut::U8(d), DataRef::U8(s)) => d.copy_from_slice(s),
            (DataMut::F32(d), DataRef::F32(s)) => d.copy_from_slice(s),
            (DataMut::I64(d), DataRef::I64(s)) => d.copy_from_slice(s),
            _ => {
                return Err(Error::Shape(format!(
                    "cannot copy a {} tensor into a {} buffer",
                    src.dtype(),
                    self.dtype()
                )));
            }
        }
        Ok(())
    }

    /// Mutable row `i` along the leading axis.
    pub fn row_mut(self, i: usize) -> Result<TensorViewMut<'a>> {
        let (&b, rest) = self
            .shape
            .split_first()
            .ok_or_else(|| Error::Shape("cannot take a row of a scalar".into()))?;
        if i >= b {
            return Err(Error::Shape(format!("row {i} out of range for leading axis {b}")));
        }
        let n = numel(rest);
        let data = match self.data {
            DataMut::U8(v) => DataMut::U8(&mut v[i * n..(i + 1) * n]),
            DataMut::F32(v) => DataMut::F32(&mut v[i * n..(i + 1) * n]),
            DataMut::I64(v) => DataMut::I64(&mut v[i * n..(i + 1) * n]),
        };
        Ok(TensorViewMut { shape: rest, data })
    }

    /// Splits along the leading axis into one mutable view per row.
    pub fn rows_mut(self) -> Result<Vec<TensorViewMut<'a>>> {
        let (&b, rest) = self
            .shape
            .split_first()
            .ok_or_else(|| Error::Shape("cannot split a scalar into rows".into()))?;
        let n = numel(rest).max(1);
        let rows = match self.data {
            DataMut::U8(v) => v.chunks_mut(n).take(b).map(DataMut::U8).collect::<Vec<_>>(),
            DataMut::F32(v) => v.chunks_mut(n).take(b).map(DataMut::F32).collect(),
            DataMut::I64(v) => v.chunks_mut(n).take(b).map(DataMut::I64).collect(),
        };
        if numel(rest) == 0 {
            return Err(Error::Shape("cannot split an empty tensor into rows".into()));
        }
        Ok(rows
            .into_iter()
            .map(|data| TensorViewMut { shape: rest, data })
            .collect())
    }

    /// Fills every byte of the buffer from `fill` (used by the conformance suite to poison
    /// buffers, so an env that does not write its whole observation is caught).
    pub fn fill_bytes(&mut self, mut fill: impl FnMut() -> u8) {
        match &mut self.data {
            DataMut::U8(v) => v.iter_mut().for_each(|x| *x = fill()),
            DataMut::F32(v) => v
                .iter_mut()
                .for_each(|x| *x = f32::from_bits(u32::from_le_bytes([fill(), fill(), fill(), fill()]))),
            DataMut::I64(v) => v.iter_mut().for_each(|x| {
                *x = i64::from_le_bytes([fill(), fill(), fill(), fill(), fill(), fill(), fill(), fill()])
            }),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn new_checks_element_count() {
        assert!(Tensor::from_f32(&[2, 3], vec![0.0; 6]).is_ok());
        let e = Tensor::from_f32(&[2, 3], vec![0.0; 5]).unwrap_err();
        assert!(e.to_string().contains("6 elements"), "{e}");
    }

    #[test]
    fn rows_and_stack_round_trip() {
        let t = Tensor::from_f32(&[3, 2], vec![1., 2., 3., 4., 5., 6.]).unwrap();
        let rows: Vec<_> = (0..3).map(|i| t.view().row(i).unwrap()).collect();
        assert_eq!(rows[1].as_f32().unwrap(), &[3., 4.]);
        let back = Tensor::stack(&rows).unwrap();
        assert!(back.bitwise_eq(&t));
    }

    #[test]
    fn first_difference_names_the_element() {
        let a = Tensor::from_u8(&[4], vec![1, 2, 3, 4]).unwrap();
        let b = Tensor::from_u8(&[4], vec![1, 2, 9, 4]).unwrap();
        assert_eq!(a.view().first_difference(b.view()).unwrap(), "element 2: 3 vs 9");
        let nan = Tensor::vector(vec![f32::NAN]);
        assert!(nan.bitwise_eq(&nan.clone()), "the same NaN bits compare equal");
    }

    #[test]
    fn writes_check_length_and_dtype() {
        let mut t = Tensor::zeros(DType::F32, &[3]);
        assert!(t.view_mut().write_f32(&[1.0, 2.0, 3.0]).is_ok());
        let e = t.view_mut().write_f32(&[1.0; 4]).unwrap_err();
        assert!(e.to_string().contains("4 f32 values"), "{e}");
        assert!(t.view_mut().write_u8(&[1, 2, 3]).is_err());
    }

    #[test]
    fn rows_mut_split_a_batch() {
        let mut t = Tensor::zeros(DType::I64, &[2, 2]);
        for (i, mut row) in t.view_mut().rows_mut().unwrap().into_iter().enumerate() {
            row.as_i64_mut().unwrap().fill(i as i64 + 1);
        }
        assert_eq!(t.as_i64().unwrap(), &[1, 1, 2, 2]);
    }

    #[test]
    fn dtype_codes_round_trip() {
        for d in [DType::U8, DType::F32, DType::I64] {
            assert_eq!(DType::from_code(d.code()).unwrap(), d);
        }
        assert!(DType::from_code(7).is_err());
    }
}
