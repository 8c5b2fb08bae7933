//! Pictures people would rather see than read: PNG grids of frames and side-by-side GIFs.

use std::path::Path;
use wm_core::{Error, Result, Tensor};

/// An RGB image being composed.
pub struct Canvas {
    /// Width in pixels.
    pub w: usize,
    /// Height in pixels.
    pub h: usize,
    /// RGB bytes, row-major.
    pub px: Vec<u8>,
}

impl Canvas {
    /// A canvas filled with `rgb`.
    pub fn new(w: usize, h: usize, rgb: [u8; 3]) -> Self {
        Canvas {
            w,
            h,
            px: rgb.iter().copied().cycle().take(w * h * 3).collect(),
        }
    }

    /// Pastes a `[fh, fw, C]` u8 frame (C = 1 gray, 3 RGB, or more: the last three channels,
    /// the newest of stacked frames) with its top-left corner at `(x, y)`, scaled by `scale`.
    pub fn paste(&mut self, frame: &Tensor, x: usize, y: usize, scale: usize) -> Result<()> {
        let (fh, fw, c) = match frame.shape() {
            [h, w, c] => (*h, *w, *c),
            s => return Err(Error::Shape(format!("frames must be [h, w, c], got {s:?}"))),
        };
        let src = frame.as_u8().ok_or_else(|| Error::Shape("frames must be u8".into()))?;
        for fy in 0..fh * scale {
            for fx in 0..fw * scale {
                let (cx, cy) = (x + fx, y + fy);
                if cx >= self.w || cy >= self.h {
                    continue;
                }
                let s = ((fy / scale) * fw + fx / scale) * c;
                let rgb = if c >= 3 {
                    [src[s + c - 3], src[s + c - 2], src[s + c - 1]]
                } else {
                    [src[s + c - 1]; 3]
                };
                let d = (cy * self.w + cx) * 3;
                self.px[d..d + 3].copy_from_slice(&rgb);
            }
        }
        Ok(())
    }

    /// Writes the canvas as a PNG, atomically.
    pub fn save_png(&self, path: &Path) -> Result<()> {
        let mut bytes = Vec::new();
        {
            let mut enc = png::Encoder::new(&mut bytes, self.w as u32, self.h as u32);
            enc.set_color(png::ColorType::Rgb);
            enc.set_depth(png::BitDepth::Eight);
            let mut w = enc
                .write_header()
                .map_err(|e| Error::other(format!("PNG encoder: {e}")))?;
            w.write_image_data(&self.px)
                .map_err(|e| Error::other(format!("PNG encoder: {e}")))?;
        }
        wm_core::write_atomic(path, &bytes)
    }

    /// The canvas as a `[h, w, 3]` tensor (a GIF frame).
    pub fn to_tensor(&self) -> Tensor {
        Tensor::from_u8(&[self.h, self.w, 3], self.px.clone()).expect("size matches")
    }
}

/// Two rows of frames: `top[i]` above `bottom[i]`, with a 2-pixel gap, scaled by `scale`.
pub fn two_rows(top: &[Tensor], bottom: &[Tensor], scale: usize) -> Result<Canvas> {
    let (fh, fw) = match top.first().map(|t| t.shape()) {
        Some([h, w, _]) => (*h * scale, *w * scale),
        _ => return Err(Error::Shape("no frames to draw".into())),
    };
    let n = top.len().max(bottom.len());
    let mut c = Canvas::new(n * (fw + 2) + 2, 2 * fh + 6, [255, 255, 255]);
    for (i, f) in top.iter().enumerate() {
        c.paste(f, 2 + i * (fw + 2), 2, scale)?;
    }
    for (i, f) in bottom.iter().enumerate() {
        c.paste(f, 2 + i * (fw + 2), fh + 4, scale)?;
    }
    Ok(c)
}
