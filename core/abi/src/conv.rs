//! Conversions between wm-core types and the C structs, used by both sides of the boundary.
//!
//! Its `unsafe` blocks rely on the crate's invariant (A3): a view built from a C struct is
//! read within the length the struct declares, only for the duration of the call that
//! received it, and sinks copy what they are given into memory Rust owns.

use crate::ffi::{WmBytes, WmNamedTensor, WmSink, WmTensor, WmTensorSink};
use std::ffi::c_void;
use wm_core::tensor::{DataMut, DataRef, numel};
use wm_core::{DType, Error, Result, Tensor, TensorDict, TensorView, TensorViewMut};

/// Describes a borrowed view as a C tensor (the data stays where it is).
pub fn ffi_tensor(t: &TensorView<'_>) -> WmTensor {
    let (data, n) = match t.data() {
        DataRef::U8(v) => (v.as_ptr() as *mut c_void, v.len()),
        DataRef::F32(v) => (v.as_ptr() as *mut c_void, v.len()),
        DataRef::I64(v) => (v.as_ptr() as *mut c_void, v.len()),
    };
    WmTensor {
        dtype: t.dtype().code(),
        ndim: t.shape().len() as u32,
        shape: t.shape().as_ptr(),
        data,
        numel: n,
    }
}

/// Describes a mutable view as a C tensor.
pub fn ffi_tensor_mut(t: &mut TensorViewMut<'_>) -> WmTensor {
    let dtype = t.dtype().code();
    let shape = t.shape().as_ptr();
    let ndim = t.shape().len() as u32;
    let (data, n) = if let Some(v) = t.as_u8_mut() {
        (v.as_mut_ptr() as *mut c_void, v.len())
    } else if let Some(v) = t.as_f32_mut() {
        (v.as_mut_ptr() as *mut c_void, v.len())
    } else {
        let v = t.as_i64_mut().expect("the only remaining dtype");
        (v.as_mut_ptr() as *mut c_void, v.len())
    };
    WmTensor {
        dtype,
        ndim,
        shape,
        data,
        numel: n,
    }
}

unsafe fn parts<'a>(t: *const WmTensor) -> Result<(&'a WmTensor, &'a [usize], DType)> {
    let t = unsafe { t.as_ref() }.ok_or_else(|| Error::Shape("null tensor pointer".into()))?;
    let shape: &[usize] = if t.ndim == 0 {
        &[]
    } else if t.shape.is_null() {
        return Err(Error::Shape("tensor with dimensions but a null shape".into()));
    } else {
        unsafe { std::slice::from_raw_parts(t.shape, t.ndim as usize) }
    };
    let dtype = DType::from_code(t.dtype)?;
    if numel(shape) != t.numel {
        return Err(Error::Shape(format!(
            "tensor of shape {shape:?} claims {} elements",
            t.numel
        )));
    }
    if t.numel > 0 && t.data.is_null() {
        return Err(Error::Shape("tensor with elements but null data".into()));
    }
    Ok((t, shape, dtype))
}

fn dangling<T>() -> *mut T {
    std::ptr::NonNull::<T>::dangling().as_ptr()
}

/// Borrows a C tensor as a view.
///
/// # Safety
/// `t` must point to a valid `WmTensor` whose shape and data outlive `'a`.
pub unsafe fn view<'a>(t: *const WmTensor) -> Result<TensorView<'a>> {
    let (t, shape, dtype) = unsafe { parts(t)? };
    let n = t.numel;
    let data = unsafe {
        match dtype {
            DType::U8 => DataRef::U8(std::slice::from_raw_parts(
                if n == 0 { dangling() } else { t.data as *const u8 },
                n,
            )),
            DType::F32 => DataRef::F32(std::slice::from_raw_parts(
                if n == 0 { dangling() } else { t.data as *const f32 },
                n,
            )),
            DType::I64 => DataRef::I64(std::slice::from_raw_parts(
                if n == 0 { dangling() } else { t.data as *const i64 },
                n,
            )),
        }
    };
    TensorView::new(shape, data)
}

/// Borrows a C tensor as a mutable view.
///
/// # Safety
/// As [`view`], and the data must be writable and not aliased during `'a`.
pub unsafe fn view_mut<'a>(t: *const WmTensor) -> Result<TensorViewMut<'a>> {
    let (t, shape, dtype) = unsafe { parts(t)? };
    let n = t.numel;
    let data = unsafe {
        match dtype {
            DType::U8 => DataMut::U8(std::slice::from_raw_parts_mut(
                if n == 0 { dangling() } else { t.data as *mut u8 },
                n,
            )),
            DType::F32 => DataMut::F32(std::slice::from_raw_parts_mut(
                if n == 0 { dangling() } else { t.data as *mut f32 },
                n,
            )),
            DType::I64 => DataMut::I64(std::slice::from_raw_parts_mut(
                if n == 0 { dangling() } else { t.data as *mut i64 },
                n,
            )),
        }
    };
    TensorViewMut::new(shape, data)
}

// ---- byte sinks -------------------------------------------------------------------------

unsafe extern "C" fn vec_write(ctx: *mut c_void, data: *const u8, len: usize) {
    if ctx.is_null() || (data.is_null() && len > 0) {
        return;
    }
    let buf = unsafe { &mut *(ctx as *mut Vec<u8>) };
    if len > 0 {
        buf.extend_from_slice(unsafe { std::slice::from_raw_parts(data, len) });
    }
}

/// A sink appending to `buf` (host side).
pub fn vec_sink(buf: &mut Vec<u8>) -> WmSink {
    WmSink {
        ctx: buf as *mut Vec<u8> as *mut c_void,
        write: Some(vec_write),
    }
}

/// Writes `bytes` into a sink (plugin side). A null sink or a null `write` drops the bytes.
///
/// # Safety
/// `sink` must be null or point to a valid `WmSink`.
pub unsafe fn sink_write(sink: *const WmSink, bytes: &[u8]) {
    if let Some(s) = unsafe { sink.as_ref() }
        && let Some(w) = s.write
    {
        unsafe { w(s.ctx, bytes.as_ptr(), bytes.len()) };
    }
}

// ---- tensor sinks -----------------------------------------------------------------------

/// The tensors a plugin produced through a [`WmTensorSink`] (host side).
#[derive(Default)]
pub struct Collected {
    /// `(name, tensor)` in the order they were allocated.
    pub tensors: Vec<(String, Tensor)>,
}

impl Collected {
    /// Removes and returns the tensor called `name`.
    pub fn take(&mut self, name: &str) -> Result<Tensor> {
        let i = self
            .tensors
            .iter()
            .position(|(n, _)| n == name)
            .ok_or_else(|| Error::Shape(format!("the plugin produced no output `{name}`")))?;
        Ok(self.tensors.swap_remove(i).1)
    }

    /// Removes `name` and returns it as an `f32` vector.
    pub fn take_f32_vec(&mut self, name: &str) -> Result<Vec<f32>> {
        match self.take(name)?.into_data() {
            wm_core::tensor::Data::F32(v) => Ok(v),
            _ => Err(Error::Shape(format!("output `{name}` must be f32"))),
        }
    }
}

const MAX_OUTPUT_ELEMENTS: usize = 1 << 31;

unsafe extern "C" fn collect_alloc(
    ctx: *mut c_void,
    name: WmBytes,
    dtype: u32,
    ndim: u32,
    shape: *const usize,
) -> *mut c_void {
    let run = || -> Option<*mut c_void> {
        let c = unsafe { (ctx as *mut Collected).as_mut()? };
        let name = String::from_utf8(unsafe { name.as_slice() }.to_vec()).ok()?;
        let dtype = DType::from_code(dtype).ok()?;
        let shape: Vec<usize> = if ndim == 0 {
            vec![]
        } else {
            unsafe { std::slice::from_raw_parts(shape.as_ref()?, ndim as usize) }.to_vec()
        };
        let n = shape.iter().try_fold(1usize, |a, &b| a.checked_mul(b))?;
        if n > MAX_OUTPUT_ELEMENTS {
            return None;
        }
        let mut t = Tensor::zeros(dtype, &shape);
        let ptr = ffi_tensor_mut(&mut t.view_mut()).data;
        c.tensors.push((name, t));
        Some(if n == 0 { dangling::<u8>() as *mut c_void } else { ptr })
    };
    std::panic::catch_unwind(std::panic::AssertUnwindSafe(run))
        .ok()
        .flatten()
        .unwrap_or(std::ptr::null_mut())
}

/// A tensor sink collecting into `c` (host side).
pub fn tensor_sink(c: &mut Collected) -> WmTensorSink {
    WmTensorSink {
        ctx: c as *mut Collected as *mut c_void,
        alloc: Some(collect_alloc),
    }
}

/// Allocates `name` through `sink` and copies `t` into it (plugin side).
///
/// # Safety
/// `sink` must point to a valid `WmTensorSink`.
pub unsafe fn sink_tensor(sink: *const WmTensorSink, name: &str, t: &Tensor) -> Result<()> {
    let s = unsafe { sink.as_ref() }.ok_or_else(|| Error::other("null output sink"))?;
    let alloc = s.alloc.ok_or_else(|| Error::other("output sink without alloc"))?;
    let ptr = unsafe {
        alloc(
            s.ctx,
            WmBytes::from_slice(name.as_bytes()),
            t.dtype().code(),
            t.shape().len() as u32,
            t.shape().as_ptr(),
        )
    };
    if ptr.is_null() {
        return Err(Error::other(format!(
            "the host refused to allocate output `{name}` of shape {:?}",
            t.shape()
        )));
    }
    let bytes = t.numel() * t.dtype().size();
    if bytes > 0 {
        let src = ffi_tensor(&t.view()).data as *const u8;
        unsafe { std::ptr::copy_nonoverlapping(src, ptr as *mut u8, bytes) };
    }
    Ok(())
}

/// Describes the tensors of a dict as C named tensors, borrowing them.
pub fn ffi_named(d: &TensorDict) -> Vec<WmNamedTensor> {
    d.iter()
        .map(|(name, t)| WmNamedTensor {
            name: WmBytes::from_slice(name.as_bytes()),
            tensor: ffi_tensor(&t.view()),
        })
        .collect()
}

/// Copies `n` C named tensors into a dict (plugin side).
///
/// # Safety
/// `items` must point to `n` valid `WmNamedTensor`s (or `n` must be 0).
pub unsafe fn dict_from_ffi(items: *const WmNamedTensor, n: usize) -> Result<TensorDict> {
    let mut d = TensorDict::new();
    if n == 0 {
        return Ok(d);
    }
    if items.is_null() {
        return Err(Error::Shape("null batch with tensors".into()));
    }
    for item in unsafe { std::slice::from_raw_parts(items, n) } {
        let name = std::str::from_utf8(unsafe { item.name.as_slice() })
            .map_err(|_| Error::Shape("tensor name is not UTF-8".into()))?;
        d.insert(name, unsafe { view(&item.tensor)? }.to_tensor());
    }
    Ok(d)
}

/// Parses a UTF-8 JSON argument; empty bytes mean `null`.
///
/// # Safety
/// `b` must describe readable bytes.
pub unsafe fn json_arg(b: WmBytes) -> Result<serde_json::Value> {
    let s = unsafe { b.as_slice() };
    if s.is_empty() {
        return Ok(serde_json::Value::Null);
    }
    serde_json::from_slice(s).map_err(|e| Error::config("<root>", format!("not valid JSON: {e}")))
}

/// A UTF-8 path argument.
///
/// # Safety
/// `b` must describe readable bytes.
pub unsafe fn path_arg(b: WmBytes) -> Result<std::path::PathBuf> {
    let s = std::str::from_utf8(unsafe { b.as_slice() }).map_err(|_| Error::Io("path is not UTF-8".into()))?;
    Ok(std::path::PathBuf::from(s))
}
