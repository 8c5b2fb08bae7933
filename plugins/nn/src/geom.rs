//! The geometry that convolutions and transposed convolutions share: a *big* image
//! `[c, h, w]` and the *small* grid `[oh, ow]` a stride-`s`, padding-`p`, kernel-`k`
//! convolution of it produces (used by the im2col kernels of `conv` and the direct kernel).

/// Geometry of a convolution of a `[c, h, w]` image to an `[oh, ow]` grid.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct Geom {
    pub c: usize,
    pub h: usize,
    pub w: usize,
    pub oh: usize,
    pub ow: usize,
    pub k: usize,
    pub s: usize,
    pub p: usize,
}

impl Geom {
    /// im2col rows: `c * k * k`.
    pub fn rows(&self) -> usize {
        self.c * self.k * self.k
    }

    /// im2col columns per sample: `oh * ow`.
    pub fn cols(&self) -> usize {
        self.oh * self.ow
    }

    /// Values in one big image.
    pub fn img(&self) -> usize {
        self.c * self.h * self.w
    }
}
