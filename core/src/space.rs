//! Spaces with gymnasium semantics: `Box`, `Discrete` and `MultiDiscrete`.
//!
//! A space says what tensors are valid observations or actions. Values of a space are
//! [`Tensor`]s: a `Box` value has the box's shape and dtype; a `Discrete` value is an `i64`
//! scalar (shape `[]`) in `start..start+n`; a `MultiDiscrete` value is an `i64` vector whose
//! element `i` lies in `0..nvec[i]`. Spaces serialise to JSON (`{"type": "box", ...}`), with
//! infinite bounds written as the strings `"inf"` and `"-inf"`.

use crate::tensor::{DType, DataRef, Tensor, TensorView, numel};
use crate::{Error, Result};
use rand::Rng;
use serde::{Deserialize, Deserializer, Serialize, Serializer};

/// The most elements one value of a space may have (2^30: a gigabyte of `u8`); a spec
/// declaring more is refused before anything is allocated for it.
pub const MAX_ELEMENTS: usize = 1 << 30;

/// A space of valid values.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case", deny_unknown_fields)]
pub enum Space {
    /// A box in R^n (or in byte values): every element between its `low` and `high`.
    Box(BoxSpace),
    /// One of `n` integers `start, start+1, ..., start+n-1`.
    Discrete {
        /// Number of values (at least 1).
        n: u64,
        /// The smallest value (gymnasium's `start`, default 0).
        #[serde(default)]
        start: i64,
    },
    /// A vector of independent discrete values, element `i` in `0..nvec[i]`.
    MultiDiscrete {
        /// The number of values of each element.
        nvec: Vec<u64>,
    },
}

/// The bounds and layout of a [`Space::Box`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BoxSpace {
    /// Shape of a value.
    pub shape: Vec<usize>,
    /// Element type: `u8` or `f32` (`i64` is accepted too).
    pub dtype: DType,
    /// Lower bound: one number for every element, or one per element.
    pub low: Bounds,
    /// Upper bound: one number for every element, or one per element.
    pub high: Bounds,
}

/// Box bounds: a single value broadcast to every element, or one value per element.
#[derive(Clone, Debug, PartialEq)]
pub enum Bounds {
    /// One bound for all elements.
    Scalar(f64),
    /// One bound per element, row-major.
    PerElement(Vec<f64>),
}

impl Bounds {
    /// The bound of element `i`.
    pub fn at(&self, i: usize) -> f64 {
        match self {
            Bounds::Scalar(v) => *v,
            Bounds::PerElement(v) => v[i],
        }
    }

    fn len_ok(&self, n: usize) -> bool {
        match self {
            Bounds::Scalar(_) => true,
            Bounds::PerElement(v) => v.len() == n,
        }
    }

    fn any_nan(&self) -> bool {
        match self {
            Bounds::Scalar(v) => v.is_nan(),
            Bounds::PerElement(v) => v.iter().any(|x| x.is_nan()),
        }
    }
}

#[derive(Serialize, Deserialize)]
#[serde(untagged)]
enum Num {
    F(f64),
    S(String),
}

impl Num {
    fn from_f64(v: f64) -> Num {
        if v.is_finite() {
            Num::F(v)
        } else if v > 0.0 {
            Num::S("inf".into())
        } else if v < 0.0 {
            Num::S("-inf".into())
        } else {
            Num::S("nan".into())
        }
    }

    fn to_f64<E: serde::de::Error>(&self) -> std::result::Result<f64, E> {
        match self {
            Num::F(v) => Ok(*v),
            Num::S(s) => match s.as_str() {
                "inf" | "+inf" | "infinity" | "Infinity" => Ok(f64::INFINITY),
                "-inf" | "-infinity" | "-Infinity" => Ok(f64::NEG_INFINITY),
                other => Err(E::custom(format!(
                    "bad bound {other:?}: expected a number, \"inf\" or \"-inf\""
                ))),
            },
        }
    }
}

#[derive(Serialize, Deserialize)]
#[serde(untagged)]
enum BoundsRepr {
    Scalar(Num),
    Array(Vec<Num>),
}

impl Serialize for Bounds {
    fn serialize<S: Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        match self {
            Bounds::Scalar(v) => BoundsRepr::Scalar(Num::from_f64(*v)).serialize(s),
            Bounds::PerElement(v) => BoundsRepr::Array(v.iter().map(|x| Num::from_f64(*x)).collect()).serialize(s),
        }
    }
}

impl<'de> Deserialize<'de> for Bounds {
    fn deserialize<D: Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        match BoundsRepr::deserialize(d)? {
            BoundsRepr::Scalar(n) => Ok(Bounds::Scalar(n.to_f64()?)),
            BoundsRepr::Array(v) => Ok(Bounds::PerElement(
                v.iter().map(|n| n.to_f64()).collect::<std::result::Result<_, _>>()?,
            )),
        }
    }
}

impl Space {
    /// A `Box` space with the same bounds for every element.
    pub fn uniform_box(shape: &[usize], dtype: DType, low: f64, high: f64) -> Space {
        Space::Box(BoxSpace {
            shape: shape.to_vec(),
            dtype,
            low: Bounds::Scalar(low),
            high: Bounds::Scalar(high),
        })
    }

    /// A `Box` space with per-element bounds (`low` and `high` must have one value per element).
    pub fn box_per_element(shape: &[usize], dtype: DType, low: Vec<f64>, high: Vec<f64>) -> Space {
        Space::Box(BoxSpace {
            shape: shape.to_vec(),
            dtype,
            low: Bounds::PerElement(low),
            high: Bounds::PerElement(high),
        })
    }

    /// `Discrete(n)` starting at 0.
    pub fn discrete(n: u64) -> Space {
        Space::Discrete { n, start: 0 }
    }

    /// Shape of one value.
    pub fn shape(&self) -> Vec<usize> {
        match self {
            Space::Box(b) => b.shape.clone(),
            Space::Discrete { .. } => vec![],
            Space::MultiDiscrete { nvec } => vec![nvec.len()],
        }
    }

    /// Element type of a value.
    pub fn dtype(&self) -> DType {
        match self {
            Space::Box(b) => b.dtype,
            _ => DType::I64,
        }
    }

    /// Number of elements of one value.
    pub fn numel(&self) -> usize {
        numel(&self.shape())
    }

    /// A zero-filled tensor of this space's shape and dtype (a buffer, not necessarily a member).
    pub fn zeros(&self) -> Tensor {
        Tensor::zeros(self.dtype(), &self.shape())
    }

    /// A zero-filled batch `[batch, ...shape]`.
    pub fn zeros_batch(&self, batch: usize) -> Tensor {
        let mut shape = vec![batch];
        shape.extend(self.shape());
        Tensor::zeros(self.dtype(), &shape)
    }

    /// Checks that the space itself is well formed: bounds ordered and of the right length,
    /// `u8` bounds within 0..=255, at least one value for discrete spaces.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(Error::Shape(m));
        match self {
            Space::Box(b) => {
                let n = match b.shape.iter().try_fold(1usize, |a, &d| a.checked_mul(d)) {
                    Some(n) if n <= MAX_ELEMENTS => n,
                    _ => {
                        return bad(format!(
                            "box shape {:?} has more than {MAX_ELEMENTS} elements, more than a value can hold",
                            b.shape
                        ));
                    }
                };
                if !b.low.len_ok(n) || !b.high.len_ok(n) {
                    return bad(format!("box bounds must have 1 or {n} values for shape {:?}", b.shape));
                }
                if b.low.any_nan() || b.high.any_nan() {
                    return bad("box bounds contain NaN".into());
                }
                // Scalar bounds are the same for every element: check them once.
                let distinct = match (&b.low, &b.high) {
                    (Bounds::Scalar(_), Bounds::Scalar(_)) => n.min(1),
                    _ => n,
                };
                for i in 0..distinct {
                    let (lo, hi) = (b.low.at(i), b.high.at(i));
                    if lo > hi {
                        return bad(format!("box element {i}: low {lo} > high {hi}"));
                    }
                    if b.dtype == DType::U8 && (lo < 0.0 || hi > 255.0 || lo.fract() != 0.0 || hi.fract() != 0.0) {
                        return bad(format!(
                            "u8 box element {i}: bounds [{lo}, {hi}] are not whole numbers within 0..=255"
                        ));
                    }
                    if b.dtype == DType::I64 && !(lo.is_finite() && hi.is_finite()) {
                        return bad(format!("i64 box element {i}: bounds must be finite"));
                    }
                }
                Ok(())
            }
            Space::Discrete { n, .. } if *n == 0 => bad("Discrete(n) needs n >= 1".into()),
            Space::Discrete { n, start } => match i64::try_from(*n).ok().and_then(|n| start.checked_add(n)) {
                Some(_) => Ok(()),
                None => bad(format!(
                    "Discrete(n = {n}, start = {start}): its values do not fit in i64"
                )),
            },
            Space::MultiDiscrete { nvec } if nvec.len() > MAX_ELEMENTS => bad(format!(
                "MultiDiscrete of {} entries, more than {MAX_ELEMENTS}",
                nvec.len()
            )),
            Space::MultiDiscrete { nvec } => match nvec.iter().position(|&k| k == 0 || i64::try_from(k).is_err()) {
                Some(i) => bad(format!(
                    "MultiDiscrete nvec[{i}] is {}; every entry must be in 1..=i64::MAX",
                    nvec[i]
                )),
                None => Ok(()),
            },
        }
    }

    /// Why `value` is not a member of this space, or `None` when it is.
    pub fn why_not_contains(&self, value: TensorView<'_>) -> Option<String> {
        if value.dtype() != self.dtype() {
            return Some(format!("dtype {} but the space wants {}", value.dtype(), self.dtype()));
        }
        if value.shape() != self.shape().as_slice() {
            return Some(format!(
                "shape {:?} but the space wants {:?}",
                value.shape(),
                self.shape()
            ));
        }
        match self {
            Space::Box(b) => (0..value.numel()).find_map(|i| {
                let x = value.get_f64(i);
                let (lo, hi) = (b.low.at(i), b.high.at(i));
                (x.is_nan() || x < lo || x > hi).then(|| format!("element {i} is {x}, outside [{lo}, {hi}]"))
            }),
            Space::Discrete { n, start } => {
                let x = value.as_i64()?[0];
                (x < *start || x >= start + *n as i64).then(|| format!("{x} is outside {start}..{}", start + *n as i64))
            }
            Space::MultiDiscrete { nvec } => {
                let v = value.as_i64()?;
                v.iter()
                    .zip(nvec)
                    .position(|(&x, &k)| x < 0 || x >= k as i64)
                    .map(|i| format!("element {i} is {}, outside 0..{}", v[i], nvec[i]))
            }
        }
    }

    /// True when `value` is a member of this space (dtype, shape and bounds).
    pub fn contains(&self, value: TensorView<'_>) -> bool {
        self.why_not_contains(value).is_none()
    }

    /// Draws a member from `rng`, as gymnasium does: uniform on bounded box elements,
    /// normal on unbounded ones, shifted exponential on half-bounded ones; uniform integers
    /// for discrete spaces.
    pub fn sample(&self, rng: &mut impl Rng) -> Tensor {
        match self {
            Space::Box(b) => {
                let n = numel(&b.shape);
                let draw = |rng: &mut _, i: usize| sample_interval(rng, b.low.at(i), b.high.at(i));
                match b.dtype {
                    DType::F32 => {
                        let v = (0..n)
                            .map(|i| {
                                let (lo, hi) = (b.low.at(i), b.high.at(i));
                                (draw(rng, i) as f32).clamp(lo as f32, hi as f32)
                            })
                            .collect();
                        Tensor::from_f32(&b.shape, v).expect("length matches shape")
                    }
                    DType::U8 => {
                        let v = (0..n)
                            .map(|i| rng.random_range(b.low.at(i) as u8..=b.high.at(i) as u8))
                            .collect();
                        Tensor::from_u8(&b.shape, v).expect("length matches shape")
                    }
                    DType::I64 => {
                        let v = (0..n)
                            .map(|i| rng.random_range(b.low.at(i) as i64..=b.high.at(i) as i64))
                            .collect();
                        Tensor::from_i64(&b.shape, v).expect("length matches shape")
                    }
                }
            }
            Space::Discrete { n, start } => Tensor::scalar_i64(start + rng.random_range(0..*n) as i64),
            Space::MultiDiscrete { nvec } => {
                let v = nvec.iter().map(|&k| rng.random_range(0..k) as i64).collect();
                Tensor::from_i64(&[nvec.len()], v).expect("length matches shape")
            }
        }
    }

    /// Clips a continuous (`f32` box) value into the space in place and returns how many
    /// elements were changed. NaN elements are an error. Other spaces are left alone (0).
    pub fn clip_in_place(&self, value: &mut [f32]) -> Result<usize> {
        let Space::Box(b) = self else { return Ok(0) };
        let mut clipped = 0;
        for (i, x) in value.iter_mut().enumerate() {
            if x.is_nan() {
                return Err(Error::InvalidValue(format!("action element {i} is NaN")));
            }
            let (lo, hi) = (b.low.at(i) as f32, b.high.at(i) as f32);
            if *x < lo || *x > hi {
                *x = x.clamp(lo, hi);
                clipped += 1;
            }
        }
        Ok(clipped)
    }
}

/// One draw with gymnasium's rule for an interval that may be unbounded on either side.
fn sample_interval(rng: &mut impl Rng, lo: f64, hi: f64) -> f64 {
    match (lo.is_finite(), hi.is_finite()) {
        (true, true) => lo + (hi - lo) * rng.random::<f64>(),
        (false, false) => standard_normal(rng),
        (true, false) => lo + exponential(rng),
        (false, true) => hi - exponential(rng),
    }
}

/// A standard normal draw (Box-Muller).
pub fn standard_normal(rng: &mut impl Rng) -> f64 {
    let u1: f64 = 1.0 - rng.random::<f64>(); // (0, 1]
    let u2: f64 = rng.random::<f64>();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

fn exponential(rng: &mut impl Rng) -> f64 {
    -(1.0 - rng.random::<f64>()).ln()
}

impl DataRef<'_> {
    /// True for an integer dtype.
    pub fn is_integer(&self) -> bool {
        !matches!(self, DataRef::F32(_))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn spaces() -> Vec<Space> {
        vec![
            Space::uniform_box(&[96, 96, 3], DType::U8, 0.0, 255.0),
            Space::box_per_element(&[3], DType::F32, vec![-1.0, 0.0, 0.0], vec![1.0, 1.0, 1.0]),
            Space::uniform_box(&[2], DType::F32, f64::NEG_INFINITY, f64::INFINITY),
            Space::uniform_box(&[2], DType::F32, 0.0, f64::INFINITY),
            Space::Discrete { n: 5, start: -2 },
            Space::MultiDiscrete { nvec: vec![3, 1, 7] },
        ]
    }

    #[test]
    fn samples_are_members_and_seeded() {
        for s in spaces() {
            s.validate().unwrap();
            let mut a = ChaCha8Rng::seed_from_u64(3);
            let mut b = ChaCha8Rng::seed_from_u64(3);
            for _ in 0..50 {
                let x = s.sample(&mut a);
                assert!(s.contains(x.view()), "{s:?}: {:?}", s.why_not_contains(x.view()));
                assert!(x.bitwise_eq(&s.sample(&mut b)), "same seed, same sample");
            }
        }
    }

    #[test]
    fn json_round_trip_including_infinities() {
        for s in spaces() {
            let json = serde_json::to_string(&s).unwrap();
            let back: Space = serde_json::from_str(&json).unwrap();
            assert_eq!(back, s, "{json}");
        }
        let json = serde_json::to_string(&spaces()[2]).unwrap();
        assert!(json.contains("\"-inf\""), "{json}");
    }

    #[test]
    fn contains_rejects_each_kind_of_mismatch() {
        let b = Space::uniform_box(&[2], DType::F32, -1.0, 1.0);
        assert!(b.contains(Tensor::vector(vec![0.5, -1.0]).view()));
        assert!(
            b.why_not_contains(Tensor::vector(vec![0.5, 1.5]).view())
                .unwrap()
                .contains("element 1")
        );
        assert!(b.why_not_contains(Tensor::vector(vec![f32::NAN, 0.0]).view()).is_some());
        assert!(
            b.why_not_contains(Tensor::vector(vec![0.0; 3]).view())
                .unwrap()
                .contains("shape")
        );
        assert!(
            b.why_not_contains(Tensor::zeros(DType::U8, &[2]).view())
                .unwrap()
                .contains("dtype")
        );
        let d = Space::discrete(3);
        assert!(d.contains(Tensor::scalar_i64(2).view()));
        assert!(!d.contains(Tensor::scalar_i64(3).view()));
        let m = Space::MultiDiscrete { nvec: vec![2, 2] };
        assert!(!m.contains(Tensor::from_i64(&[2], vec![1, 2]).unwrap().view()));
    }

    #[test]
    fn validate_catches_malformed_spaces() {
        assert!(Space::uniform_box(&[2], DType::F32, 1.0, -1.0).validate().is_err());
        assert!(Space::uniform_box(&[2], DType::U8, 0.0, 300.0).validate().is_err());
        assert!(Space::discrete(0).validate().is_err());
        assert!(Space::MultiDiscrete { nvec: vec![2, 0] }.validate().is_err());
        let wrong_len = Space::box_per_element(&[3], DType::F32, vec![0.0; 2], vec![1.0; 3]);
        assert!(wrong_len.validate().is_err());
    }

    #[test]
    fn clip_counts_and_rejects_nan() {
        let s = Space::box_per_element(&[3], DType::F32, vec![-1.0, 0.0, 0.0], vec![1.0; 3]);
        let mut a = [2.0, 0.5, -0.1];
        assert_eq!(s.clip_in_place(&mut a).unwrap(), 2);
        assert_eq!(a, [1.0, 0.5, 0.0]);
        assert!(s.clip_in_place(&mut [f32::NAN, 0.0, 0.0]).is_err());
    }

    #[test]
    fn unknown_json_fields_are_rejected() {
        let e = serde_json::from_str::<Space>(r#"{"type":"discrete","n":3,"strat":1}"#).unwrap_err();
        assert!(e.to_string().contains("strat"), "{e}");
    }
}
