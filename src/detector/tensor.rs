//! Plan-time tensors (initializers, `Constant` nodes and everything folded from them) and the
//! index arithmetic on shapes (strides, broadcasting, transposes).
//!
//! Only the planner holds these tensors; inference works on flat `f32` buffers. Integer tensors
//! exist because the shape arithmetic of exported graphs (Shape -> Slice -> Cast -> Concat ->
//! Resize) is `int64`, and it must fold to constants before the runtime plan is built. The index
//! helpers are shared by the planner, the kernels' tests and the GPU engine.

use super::DetectorError;
use super::onnx::{TensorProto, data_type};

/// The element data of a plan-time tensor.
#[derive(Clone, Debug, PartialEq)]
pub enum Data {
    F32(Vec<f32>),
    I64(Vec<i64>),
}

/// A constant tensor known at plan time.
#[derive(Clone, Debug, PartialEq)]
pub struct ConstTensor {
    pub shape: Vec<usize>,
    pub data: Data,
}

impl ConstTensor {
    pub fn f32(shape: Vec<usize>, v: Vec<f32>) -> Self {
        ConstTensor {
            shape,
            data: Data::F32(v),
        }
    }

    pub fn i64(shape: Vec<usize>, v: Vec<i64>) -> Self {
        ConstTensor {
            shape,
            data: Data::I64(v),
        }
    }

    pub fn len(&self) -> usize {
        match &self.data {
            Data::F32(v) => v.len(),
            Data::I64(v) => v.len(),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub fn is_float(&self) -> bool {
        matches!(self.data, Data::F32(_))
    }

    /// The values as `f64` (exact for everything a shape computation holds).
    pub fn to_f64(&self) -> Vec<f64> {
        match &self.data {
            Data::F32(v) => v.iter().map(|&x| x as f64).collect(),
            Data::I64(v) => v.iter().map(|&x| x as f64).collect(),
        }
    }

    /// The values as `i64` (floats truncated toward zero, as ONNX Cast does).
    pub fn to_i64(&self) -> Vec<i64> {
        match &self.data {
            Data::F32(v) => v.iter().map(|&x| x as i64).collect(),
            Data::I64(v) => v.clone(),
        }
    }

    /// The values as `f32`.
    pub fn to_f32(&self) -> Vec<f32> {
        match &self.data {
            Data::F32(v) => v.clone(),
            Data::I64(v) => v.iter().map(|&x| x as f32).collect(),
        }
    }

    /// Same dtype as `self`, new values from `f64`.
    pub fn like(&self, shape: Vec<usize>, v: Vec<f64>) -> Self {
        match self.data {
            Data::F32(_) => ConstTensor::f32(shape, v.into_iter().map(|x| x as f32).collect()),
            Data::I64(_) => ConstTensor::i64(shape, v.into_iter().map(|x| x as i64).collect()),
        }
    }

    /// Gathers elements by flat index (same dtype).
    pub fn select(&self, shape: Vec<usize>, idx: &[usize]) -> Self {
        match &self.data {
            Data::F32(v) => ConstTensor::f32(shape, idx.iter().map(|&i| v[i]).collect()),
            Data::I64(v) => ConstTensor::i64(shape, idx.iter().map(|&i| v[i]).collect()),
        }
    }
}

/// Decodes an initializer or a `Constant` node's tensor; `what` names it in errors.
pub fn from_proto(t: &TensorProto, what: &str) -> Result<ConstTensor, DetectorError> {
    let bad = |reason: String| DetectorError::Tensor {
        name: what.to_string(),
        reason,
    };
    if t.data_location == Some(1) {
        return Err(bad("external data files are not supported".into()));
    }
    let shape = t
        .dims
        .iter()
        .map(|&d| usize::try_from(d).map_err(|_| bad(format!("negative dimension {d}"))))
        .collect::<Result<Vec<_>, _>>()?;
    let n = shape
        .iter()
        .try_fold(1usize, |a, &d| a.checked_mul(d))
        .filter(|&n| n <= 1 << 32)
        .ok_or_else(|| bad(format!("shape {shape:?} is too large")))?;
    let raw = t.raw_data.as_deref().filter(|r| !r.is_empty());
    let dt = t.data_type.unwrap_or(0);
    let check = |len: usize| {
        if len == n {
            Ok(())
        } else {
            Err(bad(format!(
                "holds {len} elements but its shape {shape:?} needs {n}"
            )))
        }
    };
    let out = match dt {
        data_type::FLOAT => {
            let v: Vec<f32> = match raw {
                Some(r) => chunks::<4>(r, &bad)?
                    .map(|b| f32::from_le_bytes(*b))
                    .collect(),
                None => t.float_data.clone(),
            };
            check(v.len())?;
            ConstTensor::f32(shape, v)
        }
        data_type::DOUBLE => {
            let v: Vec<f32> = match raw {
                Some(r) => chunks::<8>(r, &bad)?
                    .map(|b| f64::from_le_bytes(*b) as f32)
                    .collect(),
                None => t.double_data.iter().map(|&x| x as f32).collect(),
            };
            check(v.len())?;
            ConstTensor::f32(shape, v)
        }
        data_type::INT64 => {
            let v: Vec<i64> = match raw {
                Some(r) => chunks::<8>(r, &bad)?
                    .map(|b| i64::from_le_bytes(*b))
                    .collect(),
                None => t.int64_data.clone(),
            };
            check(v.len())?;
            ConstTensor::i64(shape, v)
        }
        data_type::INT32 => {
            let v: Vec<i64> = match raw {
                Some(r) => chunks::<4>(r, &bad)?
                    .map(|b| i32::from_le_bytes(*b) as i64)
                    .collect(),
                None => t.int32_data.iter().map(|&x| x as i64).collect(),
            };
            check(v.len())?;
            ConstTensor::i64(shape, v)
        }
        data_type::UINT8 | data_type::INT8 | data_type::BOOL => {
            let v: Vec<i64> = match raw {
                Some(r) if dt == data_type::INT8 => r.iter().map(|&b| b as i8 as i64).collect(),
                Some(r) => r.iter().map(|&b| b as i64).collect(),
                None => t.int32_data.iter().map(|&x| x as i64).collect(),
            };
            check(v.len())?;
            ConstTensor::i64(shape, v)
        }
        other => return Err(bad(format!("unsupported data type {other}"))),
    };
    Ok(out)
}

fn chunks<'a, const N: usize>(
    raw: &'a [u8],
    bad: &dyn Fn(String) -> DetectorError,
) -> Result<impl Iterator<Item = &'a [u8; N]>, DetectorError> {
    if raw.len() % N != 0 {
        return Err(bad(format!(
            "raw_data of {} bytes is not a whole number of {N}-byte elements",
            raw.len()
        )));
    }
    Ok(raw
        .chunks_exact(N)
        .map(|c| <&[u8; N]>::try_from(c).expect("chunks_exact")))
}

/// Row-major strides of `shape`.
pub fn strides(shape: &[usize]) -> Vec<usize> {
    let mut s = vec![1; shape.len()];
    for i in (0..shape.len().saturating_sub(1)).rev() {
        s[i] = s[i + 1] * shape[i + 1];
    }
    s
}

/// Numpy broadcast of two shapes, or `None` when they are incompatible.
pub fn broadcast_shape(a: &[usize], b: &[usize]) -> Option<Vec<usize>> {
    let n = a.len().max(b.len());
    let mut out = vec![0; n];
    for i in 0..n {
        let da = if i + a.len() >= n {
            a[i + a.len() - n]
        } else {
            1
        };
        let db = if i + b.len() >= n {
            b[i + b.len() - n]
        } else {
            1
        };
        out[i] = match (da, db) {
            (x, y) if x == y => x,
            (1, y) => y,
            (x, 1) => x,
            _ => return None,
        };
    }
    Some(out)
}

/// For every element of `out_shape`, the flat index into a tensor of `shape` broadcast to it.
pub fn broadcast_index(shape: &[usize], out_shape: &[usize]) -> Vec<usize> {
    let n: usize = out_shape.iter().product();
    let off = out_shape.len() - shape.len();
    let st = strides(shape);
    let ost = strides(out_shape);
    (0..n)
        .map(|flat| {
            let mut idx = 0;
            for (d, &os) in ost.iter().enumerate() {
                let coord = (flat / os) % out_shape[d];
                if d >= off && shape[d - off] != 1 {
                    idx += coord * st[d - off];
                }
            }
            idx
        })
        .collect()
}

/// Resolves a possibly negative axis against `rank`.
pub fn norm_axis(axis: i64, rank: usize) -> Option<usize> {
    let r = rank as i64;
    let a = if axis < 0 { axis + r } else { axis };
    (0..r).contains(&a).then_some(a as usize)
}

/// `(b, r, c)` when transposing `shape` by `perm` is `[b, r, c] -> [b, c, r]` after merging
/// axes that stay adjacent and dropping unit axes.
pub fn as_batched_2d(shape: &[usize], perm: &[usize]) -> Option<(usize, usize, usize)> {
    // Runs of output axes that are consecutive input axes: (first input axis, size).
    let mut groups: Vec<(usize, usize, usize)> = Vec::new(); // (start, end, size)
    for &p in perm.iter().filter(|&&p| shape[p] != 1) {
        match groups.last_mut() {
            Some(g) if g.1 == p || (g.1..p).all(|a| shape[a] == 1) && g.1 <= p => {
                g.1 = p + 1;
                g.2 *= shape[p];
            }
            _ => groups.push((p, p + 1, shape[p])),
        }
    }
    match groups[..] {
        [g1, g2] if g2.0 < g1.0 => Some((1, g2.2, g1.2)),
        [g0, g1, g2] if g0.0 < g2.0 && g2.0 < g1.0 => Some((g0.2, g2.2, g1.2)),
        _ => None,
    }
}

/// Output shape and, per output element, the source flat index of a transpose.
pub fn transpose_index(shape: &[usize], perm: &[usize]) -> (Vec<usize>, Vec<usize>) {
    let out: Vec<usize> = perm.iter().map(|&p| shape[p]).collect();
    let st = strides(shape);
    let ost = strides(&out);
    let n: usize = out.iter().product();
    let idx = (0..n)
        .map(|flat| {
            perm.iter()
                .enumerate()
                .map(|(d, &p)| (flat / ost[d]) % out[d] * st[p])
                .sum()
        })
        .collect();
    (out, idx)
}
