//! Activations applied in place after a convolution or a layer, and their gradients, for
//! every kernel of the crate (`conv`, the direct kernel, the ops' backward passes).

use crate::Act;
use crate::par::{parts, ranges, run_all, zeros};
use crate::simd::dispatch;

/// Applies `act` to `v` in place (inlined into the `dispatch!`ed callers).
#[inline(always)]
pub(crate) fn act_in_place(act: Act, v: &mut [f32]) {
    match act {
        Act::Identity => {}
        // `if` rather than `max`, which would turn NaN into 0.
        Act::Relu => v.iter_mut().for_each(|x| *x = if *x < 0.0 { 0.0 } else { *x }),
        Act::Sigmoid => v.iter_mut().for_each(|x| *x = crate::simd::sigmoid(*x)),
    }
}

dispatch! {
    /// Applies `act` to `v` in place.
    pub(crate) fn activate(act: Act, v: &mut [f32]) {
        act_in_place(act, v)
    }
}

dispatch! {
    /// `dz = dy * act'` given the activation's output `y`.
    fn act_grad(act: Act, y: &[f32], dy: &[f32], dz: &mut [f32]) {
        let it = dz.iter_mut().zip(y.iter().zip(dy));
        match act {
            Act::Identity => it.for_each(|(d, (_, &g))| *d = g),
            Act::Relu => it.for_each(|(d, (&y, &g))| *d = if y > 0.0 { g } else { 0.0 }),
            Act::Sigmoid => it.for_each(|(d, (&y, &g))| *d = g * y * (1.0 - y)),
        }
    }
}

/// The gradient before an activation: `dy * act'(x)` computed from the activation's output
/// `y` (ReLU: `dy` where `y > 0`; sigmoid: `dy * y * (1 - y)`), in parallel parts.
pub(crate) fn act_backward(act: Act, y: &[f32], dy: &[f32]) -> Vec<f32> {
    assert_eq!(y.len(), dy.len(), "activation output and gradient differ in size");
    let n = dy.len();
    let mut dz = zeros(n);
    const CHUNK: usize = 1 << 14;
    let chunks = n.div_ceil(CHUNK);
    let mut rest: &mut [f32] = &mut dz;
    let mut items = Vec::new();
    for r in ranges(chunks, parts(4 * n, chunks)) {
        let (at, end) = (r.start * CHUNK, (r.end * CHUNK).min(n));
        let (head, tail) = rest.split_at_mut(end - at);
        items.push((at, head));
        rest = tail;
    }
    run_all(items, |(at, dzs)| {
        let len = dzs.len();
        act_grad(act, &y[at..at + len], &dy[at..at + len], dzs);
    });
    dz
}
