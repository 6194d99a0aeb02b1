//! Tiny hand-built ONNX graphs for the planner's unit tests.

use crate::detector::onnx::{
    AttributeProto, Dimension, GraphProto, ModelProto, NodeProto, OperatorSetIdProto, TensorProto,
    TensorShapeProto, TypeProto, TypeProtoTensor, ValueInfoProto,
};
use crate::detector::{DetectorError, Plan, PlanOptions};

/// A float32 value declaration with fixed dimensions.
pub fn value_info(name: &str, dims: &[i64]) -> ValueInfoProto {
    ValueInfoProto {
        name: Some(name.into()),
        r#type: Some(TypeProto {
            tensor_type: Some(TypeProtoTensor {
                elem_type: Some(1),
                shape: Some(TensorShapeProto {
                    dim: dims
                        .iter()
                        .map(|&d| Dimension {
                            dim_value: Some(d),
                            dim_param: None,
                        })
                        .collect(),
                }),
            }),
        }),
    }
}

/// A node named `name` whose outputs are `outputs`.
pub fn node(
    name: &str,
    op: &str,
    inputs: &[&str],
    outputs: &[&str],
    attrs: Vec<AttributeProto>,
) -> NodeProto {
    NodeProto {
        input: inputs.iter().map(|s| s.to_string()).collect(),
        output: outputs.iter().map(|s| s.to_string()).collect(),
        name: Some(name.into()),
        op_type: Some(op.into()),
        attribute: attrs,
        domain: None,
    }
}

pub fn ints(name: &str, v: &[i64]) -> AttributeProto {
    AttributeProto {
        name: Some(name.into()),
        ints: v.to_vec(),
        r#type: Some(7),
        ..Default::default()
    }
}

pub fn int(name: &str, v: i64) -> AttributeProto {
    AttributeProto {
        name: Some(name.into()),
        i: Some(v),
        r#type: Some(2),
        ..Default::default()
    }
}

pub fn string(name: &str, v: &str) -> AttributeProto {
    AttributeProto {
        name: Some(name.into()),
        s: Some(v.as_bytes().to_vec()),
        r#type: Some(3),
        ..Default::default()
    }
}

pub fn f32_tensor(name: &str, dims: &[i64], v: &[f32]) -> TensorProto {
    TensorProto {
        dims: dims.to_vec(),
        data_type: Some(1),
        name: Some(name.into()),
        float_data: v.to_vec(),
        ..Default::default()
    }
}

pub fn i64_tensor(name: &str, v: &[i64]) -> TensorProto {
    TensorProto {
        dims: vec![v.len() as i64],
        data_type: Some(7),
        name: Some(name.into()),
        int64_data: v.to_vec(),
        ..Default::default()
    }
}

pub fn i64_scalar(name: &str, v: i64) -> TensorProto {
    TensorProto {
        dims: vec![],
        ..i64_tensor(name, &[v])
    }
}

/// A model (opset 13) with one float input `x` of `dims`.
pub fn model(
    nodes: Vec<NodeProto>,
    init: Vec<TensorProto>,
    dims: &[i64],
    outputs: &[&str],
) -> ModelProto {
    ModelProto {
        ir_version: Some(7),
        producer_name: Some("plan-unit-test".into()),
        producer_version: None,
        graph: Some(GraphProto {
            node: nodes,
            name: Some("g".into()),
            initializer: init,
            input: vec![value_info("x", dims)],
            output: outputs.iter().map(|o| value_info(o, &[])).collect(),
            value_info: vec![],
        }),
        opset_import: vec![OperatorSetIdProto {
            domain: Some(String::new()),
            version: Some(13),
        }],
    }
}

/// Plans `model(nodes, init, dims, outputs)` at its declared size.
pub fn plan(
    nodes: Vec<NodeProto>,
    init: Vec<TensorProto>,
    dims: &[i64],
    outputs: &[&str],
) -> Result<Plan, DetectorError> {
    Plan::new(&model(nodes, init, dims, outputs), &PlanOptions::default())
}

/// The shape of the value the graph output `name` ends up in.
pub fn out_shape(p: &Plan, name: &str) -> Vec<usize> {
    let id = p
        .outputs
        .iter()
        .find(|o| o.0 == name)
        .unwrap_or_else(|| panic!("no output {name}"))
        .1;
    p.values[id].shape.clone()
}

/// A 1x1 convolution of `c` channels on a 4x4 map, no activation (for hand-built steps).
pub fn pointwise_conv(c: usize) -> crate::detector::ir::ConvParams {
    let w = f32_tensor("w", &[c as i64, c as i64, 1, 1], &vec![1.0; c * c]);
    let p = plan(
        vec![node("c", "Conv", &["x", "w"], &["y"], vec![])],
        vec![w],
        &[1, c as i64, 4, 4],
        &["y"],
    )
    .expect("a 1x1 conv plans");
    match &p.steps[0].op {
        crate::detector::ir::Op::Conv(params) => (**params).clone(),
        other => panic!("not a conv: {other:?}"),
    }
}

/// A step named `name`.
pub fn step(
    name: &str,
    op: crate::detector::ir::Op,
    inputs: &[usize],
    outputs: &[usize],
) -> crate::detector::ir::Step {
    crate::detector::ir::Step {
        name: name.into(),
        op,
        inputs: inputs.to_vec(),
        outputs: outputs.to_vec(),
    }
}
