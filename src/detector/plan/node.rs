//! What every lowering pass says about a node it refuses: the error naming the node, the checked
//! conversion of ONNX's i64 attributes, and the operators the engine runs.

use crate::detector::DetectorError;
use crate::detector::onnx::NodeProto;

/// Operators the engine runs (after folding); listed in "unsupported operator" errors.
pub const RUNTIME_OPS: &str = "Conv, Gemm, MatMul (constant B), Relu, Sigmoid, HardSigmoid, \
     HardSwish, Add, Sub, Mul, Div, Pow, Concat, MaxPool, GlobalAveragePool, Resize (nearest), \
     Reshape, Flatten, Squeeze, Unsqueeze, Identity, Transpose, Split, Slice, Gather; plus, on constants, Constant, ConstantOfShape, Shape, Cast, Floor, Ceil, Sqrt, Neg";

pub(super) fn node_err(node: &NodeProto, reason: impl Into<String>) -> DetectorError {
    DetectorError::Node {
        node: node.label(),
        reason: reason.into(),
    }
}

pub(super) fn to_usize(
    v: &[i64],
    node: &NodeProto,
    what: &str,
) -> Result<Vec<usize>, DetectorError> {
    v.iter()
        .map(|&x| {
            usize::try_from(x)
                .map_err(|_| node_err(node, format!("{what} has a negative value {x}")))
        })
        .collect()
}
