//! Lowering of the operators with a window or weights: convolution (and Gemm/MatMul, planned as
//! 1x1 convolutions so they share its GEMM), max pooling and nearest-neighbour resize.

use super::lower::Planner;
use super::node::{node_err, to_usize};
use super::shapes::conv_pads;
use crate::detector::DetectorError;
use crate::detector::activation::Act;
use crate::detector::ir::{ConvParams, MAX_POOL_WIDTH, Op, PoolParams};
use crate::detector::onnx::NodeProto;

impl Planner {
    pub(super) fn conv(&mut self, node: &NodeProto) -> Result<(), DetectorError> {
        let x = self.req_input(node, 0)?;
        let s = self.shape_of(&x);
        let w = self
            .const_input(node, 1)?
            .ok_or_else(|| node_err(node, "missing weights"))?;
        let [n, cin, h, wd] = s[..] else {
            return Err(node_err(node, format!("input is not NCHW: {s:?}")));
        };
        let [cout, cin_g, kh, kw] = w.shape[..] else {
            return Err(node_err(
                node,
                format!("weights are not 4-D: {:?}", w.shape),
            ));
        };
        if cout == 0 || kh == 0 || kw == 0 {
            return Err(node_err(node, format!("empty weights {:?}", w.shape)));
        }
        let group = node.attr_i("group").unwrap_or(1);
        let group = usize::try_from(group)
            .ok()
            .filter(|&g| g > 0 && cin % g == 0 && cout % g == 0 && cin / g == cin_g)
            .ok_or_else(|| {
                node_err(
                    node,
                    format!(
                        "group {group} does not fit input channels {cin} and weights {:?}",
                        w.shape
                    ),
                )
            })?;
        let bias = match self.const_input(node, 2)? {
            Some(b) if b.len() == cout => b.to_f32(),
            Some(b) => {
                return Err(node_err(
                    node,
                    format!("bias has {} values for {cout} outputs", b.len()),
                ));
            }
            None => vec![0.0; cout],
        };
        if let Some(ks) = node.attr_ints("kernel_shape")
            && ks != [kh as i64, kw as i64]
        {
            return Err(node_err(
                node,
                format!("kernel_shape {ks:?} disagrees with weights"),
            ));
        }
        let two = |name: &str| -> Result<[usize; 2], DetectorError> {
            match node.attr_ints(name) {
                None => Ok([1, 1]),
                Some(v) => match to_usize(v, node, name)?[..] {
                    [a, b] if a > 0 && b > 0 => Ok([a, b]),
                    _ => Err(node_err(
                        node,
                        format!("{name} must be two positive values, got {v:?}"),
                    )),
                },
            }
        };
        let [sh, sw] = two("strides")?;
        let [dh, dw] = two("dilations")?;
        let pads = conv_pads(node, [h, wd], [kh, kw], [sh, sw], [dh, dw])?;
        let out = |len: usize, k: usize, s: usize, d: usize, p0: usize, p1: usize| {
            let eff = d * (k - 1) + 1;
            (len + p0 + p1).checked_sub(eff).map(|v| v / s + 1)
        };
        let (Some(oh), Some(ow)) = (
            out(h, kh, sh, dh, pads[0], pads[2]),
            out(wd, kw, sw, dw, pads[1], pads[3]),
        ) else {
            return Err(node_err(
                node,
                format!("kernel larger than the padded input {s:?}"),
            ));
        };
        let params = ConvParams {
            n,
            cin,
            h,
            w: wd,
            cout,
            oh,
            ow,
            kh,
            kw,
            sh,
            sw,
            ph: pads[0],
            pw: pads[1],
            dh,
            dw,
            group,
            weight: w.to_f32(),
            bias,
            act: Act::None,
        };
        let id = self.rt(&x, &node.input[0]);
        self.push_step(
            node,
            Op::Conv(Box::new(params)),
            vec![id],
            vec![vec![n, cout, oh, ow]],
        )
    }

    /// `Gemm` (`Y = alpha * A B + beta * C`, B constant) and `MatMul` with a constant 2-D `B`,
    /// planned as a 1x1 convolution of `rows` 1x1 maps so they share the convolution's GEMM,
    /// bias and fused activation. `C` must broadcast as a per-column bias.
    pub(super) fn fully_connected(
        &mut self,
        node: &NodeProto,
        op: &str,
    ) -> Result<(), DetectorError> {
        let a = self.req_input(node, 0)?;
        let sa = self.shape_of(&a);
        let b = self
            .const_input(node, 1)?
            .ok_or_else(|| node_err(node, "missing B"))?;
        let [kb0, kb1] = b.shape[..] else {
            return Err(node_err(
                node,
                format!("B must be a 2-D constant, got {:?}", b.shape),
            ));
        };
        let gemm = op == "Gemm";
        if gemm && sa.len() != 2 {
            return Err(node_err(node, format!("A must be 2-D, got {sa:?}")));
        }
        if gemm && node.attr_i("transA").unwrap_or(0) != 0 {
            return Err(node_err(node, "transA=1 is not supported"));
        }
        let Some((&k, lead)) = sa.split_last() else {
            return Err(node_err(node, "A is a scalar"));
        };
        let trans_b = gemm && node.attr_i("transB").unwrap_or(0) != 0;
        let (bk, cout) = if trans_b { (kb1, kb0) } else { (kb0, kb1) };
        if bk != k || k == 0 || cout == 0 {
            return Err(node_err(
                node,
                format!("A {sa:?} and B {:?} do not multiply", b.shape),
            ));
        }
        let alpha = if gemm {
            node.attr_f("alpha").unwrap_or(1.0)
        } else {
            1.0
        };
        let bv = b.to_f32();
        // The convolution wants `[cout, k]` rows.
        let weight: Vec<f32> = if trans_b {
            bv.iter().map(|&v| alpha * v).collect()
        } else {
            (0..cout * k)
                .map(|i| alpha * bv[(i % k) * cout + i / k])
                .collect()
        };
        let bias = match self.const_input(node, 2)? {
            Some(c) if gemm => {
                let beta = node.attr_f("beta").unwrap_or(1.0);
                let v = c.to_f32();
                let rows_one = c.shape.len() < 2 || c.shape[0] == 1;
                match v.len() {
                    1 => vec![beta * v[0]; cout],
                    n if n == cout && rows_one => v.iter().map(|&x| beta * x).collect(),
                    _ => {
                        return Err(node_err(
                            node,
                            format!("C {:?} is not a per-column bias of {cout}", c.shape),
                        ));
                    }
                }
            }
            _ => vec![0.0; cout],
        };
        let rows: usize = lead.iter().product();
        let params = ConvParams {
            n: rows,
            cin: k,
            h: 1,
            w: 1,
            cout,
            oh: 1,
            ow: 1,
            kh: 1,
            kw: 1,
            sh: 1,
            sw: 1,
            ph: 0,
            pw: 0,
            dh: 1,
            dw: 1,
            group: 1,
            weight,
            bias,
            act: Act::None,
        };
        let mut out = lead.to_vec();
        out.push(cout);
        let id = self.rt(&a, &node.input[0]);
        self.push_step(node, Op::Conv(Box::new(params)), vec![id], vec![out])
    }

    pub(super) fn maxpool(&mut self, node: &NodeProto) -> Result<(), DetectorError> {
        let x = self.req_input(node, 0)?;
        let s = self.shape_of(&x);
        let [n, c, h, w] = s[..] else {
            return Err(node_err(node, format!("input is not NCHW: {s:?}")));
        };
        if w > MAX_POOL_WIDTH {
            return Err(node_err(
                node,
                format!("input width {w} is above {}", MAX_POOL_WIDTH),
            ));
        }
        let k = node
            .attr_ints("kernel_shape")
            .ok_or_else(|| node_err(node, "kernel_shape is required"))?;
        let [kh, kw] = to_usize(k, node, "kernel_shape")?[..] else {
            return Err(node_err(node, "only 2-D pooling is supported"));
        };
        let strides = match node.attr_ints("strides") {
            Some(v) => to_usize(v, node, "strides")?,
            None => vec![1, 1],
        };
        if node
            .attr_ints("dilations")
            .is_some_and(|d| d.iter().any(|&v| v != 1))
        {
            return Err(node_err(node, "dilated pooling is not supported"));
        }
        if node.attr_i("ceil_mode").unwrap_or(0) != 0 {
            return Err(node_err(node, "ceil_mode=1 is not supported"));
        }
        let [sh, sw] = strides[..] else {
            return Err(node_err(node, "strides must have two values"));
        };
        if kh == 0 || kw == 0 || sh == 0 || sw == 0 {
            return Err(node_err(node, "kernel and strides must be positive"));
        }
        let pads = conv_pads(node, [h, w], [kh, kw], [sh, sw], [1, 1])?;
        let oh = (h + pads[0] + pads[2]).checked_sub(kh).map(|v| v / sh + 1);
        let ow = (w + pads[1] + pads[3]).checked_sub(kw).map(|v| v / sw + 1);
        let (Some(oh), Some(ow)) = (oh, ow) else {
            return Err(node_err(node, "kernel larger than the padded input"));
        };
        let p = PoolParams {
            kh,
            kw,
            sh,
            sw,
            ph: pads[0],
            pw: pads[1],
        };
        let id = self.rt(&x, &node.input[0]);
        self.push_step(node, Op::MaxPool(p), vec![id], vec![vec![n, c, oh, ow]])
    }

    pub(super) fn resize(&mut self, node: &NodeProto, opset: i64) -> Result<(), DetectorError> {
        let x = self.req_input(node, 0)?;
        let s = self.shape_of(&x);
        let mode = node.attr_s("mode").unwrap_or_else(|| "nearest".into());
        if mode != "nearest" {
            return Err(node_err(
                node,
                format!("mode `{mode}` is not supported (only nearest)"),
            ));
        }
        // Opset 10 (and Upsample) take (X, scales); 11+ take (X, roi, scales, sizes).
        let (scales, sizes) = if opset < 11 || node.op_type.as_deref() == Some("Upsample") {
            (self.const_input(node, 1)?, None)
        } else {
            (self.const_input(node, 2)?, self.const_input(node, 3)?)
        };
        let rank = s.len();
        let (out, scale): (Vec<usize>, Vec<f64>) = match (sizes, scales) {
            (Some(sz), _) if !sz.is_empty() => {
                let o = to_usize(&sz.to_i64(), node, "sizes")?;
                let sc = o
                    .iter()
                    .zip(&s)
                    .map(|(&o, &i)| o as f64 / i.max(1) as f64)
                    .collect();
                (o, sc)
            }
            (_, Some(sc)) if !sc.is_empty() => {
                let sc = sc.to_f64();
                let o = s
                    .iter()
                    .zip(&sc)
                    .map(|(&i, &f)| (i as f64 * f).floor() as usize)
                    .collect();
                (o, sc)
            }
            _ => return Err(node_err(node, "needs constant scales or sizes")),
        };
        if out.len() != rank || rank < 2 || out[..rank - 2] != s[..rank - 2] {
            return Err(node_err(
                node,
                format!("only the last two axes may be resized ({s:?} -> {out:?})"),
            ));
        }
        let ctm = node
            .attr_s("coordinate_transformation_mode")
            .unwrap_or_else(|| {
                if opset < 11 {
                    "asymmetric".into()
                } else {
                    "half_pixel".into()
                }
            });
        let nearest = node
            .attr_s("nearest_mode")
            .unwrap_or_else(|| "round_prefer_floor".into());
        let map = |axis: usize| -> Result<Vec<u32>, DetectorError> {
            let (inn, o, sc) = (s[axis], out[axis], scale[axis]);
            (0..o)
                .map(|i| {
                    let x = match ctm.as_str() {
                        "asymmetric" => i as f64 / sc,
                        "half_pixel" => (i as f64 + 0.5) / sc - 0.5,
                        "pytorch_half_pixel" if o > 1 => (i as f64 + 0.5) / sc - 0.5,
                        "pytorch_half_pixel" => 0.0,
                        "align_corners" if o > 1 => {
                            i as f64 * (inn as f64 - 1.0) / (o as f64 - 1.0)
                        }
                        "align_corners" => 0.0,
                        other => {
                            return Err(node_err(
                                node,
                                format!(
                                    "coordinate_transformation_mode `{other}` is not supported"
                                ),
                            ));
                        }
                    };
                    let r = match nearest.as_str() {
                        "floor" => x.floor(),
                        "ceil" => x.ceil(),
                        "round_prefer_ceil" => (x + 0.5).floor(),
                        "round_prefer_floor" => (x - 0.5).ceil(),
                        other => {
                            return Err(node_err(
                                node,
                                format!("nearest_mode `{other}` is not supported"),
                            ));
                        }
                    };
                    Ok(r.clamp(0.0, inn as f64 - 1.0) as u32)
                })
                .collect()
        };
        let rows = map(rank - 2)?;
        let cols = map(rank - 1)?;
        let id = self.rt(&x, &node.input[0]);
        self.push_step(node, Op::ResizeNearest { rows, cols }, vec![id], vec![out])
    }
}

#[cfg(test)]
mod tests {
    use crate::detector::DetectorError;
    use crate::detector::activation::Act;
    use crate::detector::ir::Op;
    use crate::detector::onnx::AttributeProto;
    use crate::detector::plan::test_graph::{f32_tensor, int, ints, node, out_shape, plan, string};

    fn conv(
        dims: &[i64],
        w: &[i64],
        attrs: Vec<AttributeProto>,
    ) -> Result<Vec<usize>, DetectorError> {
        let n: i64 = w.iter().product();
        let p = plan(
            vec![node("c", "Conv", &["x", "w"], &["y"], attrs)],
            vec![f32_tensor("w", w, &vec![0.5; n as usize])],
            dims,
            &["y"],
        )?;
        Ok(out_shape(&p, "y"))
    }

    #[test]
    fn conv_output_shapes() {
        let s = |v: &[i64]| ints("strides", v);
        let pads = |v: &[i64]| ints("pads", v);
        assert_eq!(
            conv(
                &[1, 3, 8, 8],
                &[4, 3, 3, 3],
                vec![s(&[2, 2]), pads(&[1, 1, 1, 1])]
            )
            .unwrap(),
            [1, 4, 4, 4]
        );
        assert_eq!(
            conv(&[1, 3, 7, 9], &[2, 3, 3, 1], vec![]).unwrap(),
            [1, 2, 5, 9]
        );
        assert_eq!(
            conv(
                &[1, 2, 9, 9],
                &[2, 2, 3, 3],
                vec![ints("dilations", &[2, 2])]
            )
            .unwrap(),
            [1, 2, 5, 5]
        );
        // Depthwise: one input channel per group.
        assert_eq!(
            conv(
                &[1, 4, 6, 6],
                &[4, 1, 3, 3],
                vec![int("group", 4), string("auto_pad", "SAME_UPPER")]
            )
            .unwrap(),
            [1, 4, 6, 6]
        );
    }

    #[test]
    fn conv_errors_name_the_node() {
        for (dims, w, attrs) in [
            (&[1, 4, 6, 6][..], &[4, 2, 3, 3][..], vec![int("group", 3)]),
            (&[1, 1, 2, 2], &[1, 1, 3, 3], vec![]),
            (&[1, 1, 4], &[1, 1, 3, 3], vec![]),
            (
                &[1, 1, 4, 4],
                &[1, 1, 3, 3],
                vec![ints("kernel_shape", &[2, 2])],
            ),
            (&[1, 1, 4, 4], &[1, 1, 3, 3], vec![ints("strides", &[0, 1])]),
        ] {
            let e = conv(dims, w, attrs).unwrap_err();
            assert!(
                matches!(&e, DetectorError::Node { node, .. } if node == "c (Conv)"),
                "{e}"
            );
        }
    }

    #[test]
    fn maxpool_shapes_and_limits() {
        let pool = |attrs: Vec<AttributeProto>, dims: &[i64]| {
            plan(
                vec![node("p", "MaxPool", &["x"], &["y"], attrs)],
                vec![],
                dims,
                &["y"],
            )
            .map(|p| out_shape(&p, "y"))
        };
        let k = |v: i64| ints("kernel_shape", &[v, v]);
        // SPPF's 5x5 stride-1 pool keeps the size.
        assert_eq!(
            pool(vec![k(5), ints("pads", &[2, 2, 2, 2])], &[1, 8, 10, 10]).unwrap(),
            [1, 8, 10, 10]
        );
        assert_eq!(
            pool(vec![k(2), ints("strides", &[2, 2])], &[1, 1, 7, 8]).unwrap(),
            [1, 1, 3, 4]
        );
        assert!(pool(vec![k(2), int("ceil_mode", 1)], &[1, 1, 4, 4]).is_err());
        assert!(pool(vec![], &[1, 1, 4, 4]).is_err());
        let wide = crate::detector::ir::MAX_POOL_WIDTH as i64 + 1;
        let e = pool(vec![k(1)], &[1, 1, 1, wide]).unwrap_err().to_string();
        assert!(e.contains("p (MaxPool)") && e.contains("width"), "{e}");
    }

    #[test]
    fn resize_maps_rows_and_columns() {
        let p = plan(
            vec![node("r", "Resize", &["x", "", "scales"], &["y"], vec![])],
            vec![f32_tensor("scales", &[4], &[1.0, 1.0, 2.0, 2.0])],
            &[1, 2, 3, 2],
            &["y"],
        )
        .unwrap();
        assert_eq!(out_shape(&p, "y"), [1, 2, 6, 4]);
        let Op::ResizeNearest { rows, cols } = &p.steps[0].op else {
            panic!("{:?}", p.steps[0].op)
        };
        // half_pixel + round_prefer_floor (the defaults) of a 2x upsample.
        assert_eq!(rows, &[0, 0, 1, 1, 2, 2]);
        assert_eq!(cols, &[0, 0, 1, 1]);
        let e = plan(
            vec![node(
                "r",
                "Resize",
                &["x", "", "scales"],
                &["y"],
                vec![string("mode", "linear")],
            )],
            vec![f32_tensor("scales", &[4], &[1.0, 1.0, 2.0, 2.0])],
            &[1, 2, 3, 2],
            &["y"],
        )
        .unwrap_err();
        assert!(e.to_string().contains("r (Resize)"), "{e}");
    }

    #[test]
    fn gemm_becomes_a_pointwise_conv() {
        // Y = 2 * A B^T + 1 with B [3, 2]: the conv rows are B's rows, scaled.
        let b = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0];
        let alpha = crate::detector::onnx::AttributeProto {
            name: Some("alpha".into()),
            f: Some(2.0),
            r#type: Some(1),
            ..Default::default()
        };
        let p = plan(
            vec![node(
                "fc",
                "Gemm",
                &["x", "b", "c"],
                &["y"],
                vec![int("transB", 1), alpha],
            )],
            vec![f32_tensor("b", &[3, 2], &b), f32_tensor("c", &[1], &[1.0])],
            &[5, 2],
            &["y"],
        )
        .unwrap();
        assert_eq!(out_shape(&p, "y"), [5, 3]);
        let Op::Conv(c) = &p.steps[0].op else {
            panic!()
        };
        assert_eq!((c.n, c.cin, c.cout, c.act), (5, 2, 3, Act::None));
        assert_eq!(c.weight, b.map(|v| 2.0 * v));
        assert_eq!(c.bias, [1.0; 3]);
        assert!(c.is_pointwise());
    }
}
