// The detector's GPU kernels (src/detector/gpu_engine.rs): one entry point per operator, all
// over flat f32 NCHW buffers, one invocation per output element. Every entry reads its geometry
// from `p` (u[0] is always the element count); the host binds exactly the buffers an entry uses.
// CPU twins: src/detector/kernels.rs and activation.rs.

struct Params {
    u: array<vec4<u32>, 6>,
    f: vec4<f32>,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read_write> y: array<f32>;
@group(0) @binding(3) var<storage, read> b: array<f32>;
@group(0) @binding(4) var<storage, read> c: array<f32>;
@group(0) @binding(5) var<storage, read> idx: array<u32>;

fn pu(i: u32) -> u32 {
    return p.u[i / 4u][i % 4u];
}

fn linear_id(wid: vec3<u32>, nwg: vec3<u32>, lid: vec3<u32>) -> u32 {
    return (wid.y * nwg.x + wid.x) * 64u + lid.x;
}

// Activation codes as in activation.rs: 0 none, 1 relu, 2 sigmoid, 3 silu, 4 hardswish,
// 5 hardsigmoid (alpha = f.x, beta = f.y).
fn act(v: f32, code: u32) -> f32 {
    switch code {
        case 1u: { return max(v, 0.0); }
        case 2u: { return 1.0 / (1.0 + exp(-v)); }
        case 3u: { return v / (1.0 + exp(-v)); }
        case 4u: { return v * clamp(v + 3.0, 0.0, 6.0) / 6.0; }
        case 5u: { return clamp(p.f.x * v + p.f.y, 0.0, 1.0); }
        default: { return v; }
    }
}

// Direct convolution with bias and fused activation. u: [total, cin, h, w, cout, oh, ow, kh,
// kw, sh, sw, ph, pw, dh, dw, group, act]; weights in b ([cout, cin/group, kh, kw]), bias in c.
@compute @workgroup_size(64)
fn conv(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_id) lid: vec3<u32>) {
    let i = linear_id(wid, nwg, lid);
    if i >= pu(0u) { return; }
    let cin = pu(1u); let h = pu(2u); let w = pu(3u); let cout = pu(4u);
    let oh = pu(5u); let ow = pu(6u); let kh = pu(7u); let kw = pu(8u);
    let sh = pu(9u); let sw = pu(10u); let ph = pu(11u); let pw = pu(12u);
    let dh = pu(13u); let dw = pu(14u); let groups = pu(15u);
    let ox = i % ow;
    let oy = (i / ow) % oh;
    let co = (i / (ow * oh)) % cout;
    let n = i / (ow * oh * cout);
    let cig = cin / groups;
    let g = co / (cout / groups);
    var acc = c[co];
    for (var ci = 0u; ci < cig; ci++) {
        let xc = ((n * cin + g * cig + ci) * h) * w;
        let wc = (co * cig + ci) * kh * kw;
        for (var ky = 0u; ky < kh; ky++) {
            let iy = i32(oy * sh + ky * dh) - i32(ph);
            if iy < 0 || iy >= i32(h) { continue; }
            for (var kx = 0u; kx < kw; kx++) {
                let ix = i32(ox * sw + kx * dw) - i32(pw);
                if ix < 0 || ix >= i32(w) { continue; }
                acc += x[xc + u32(iy) * w + u32(ix)] * b[wc + ky * kw + kx];
            }
        }
    }
    y[i] = act(acc, pu(16u));
}

// u: [total, act].
@compute @workgroup_size(64)
fn activation(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
              @builtin(local_invocation_id) lid: vec3<u32>) {
    let i = linear_id(wid, nwg, lid);
    if i >= pu(0u) { return; }
    y[i] = act(x[i], pu(1u));
}

// 0 add, 1 sub, 2 mul, 3 div, 4 pow (x^2 exact, as the CPU).
fn binop(a: f32, v: f32, kind: u32) -> f32 {
    switch kind {
        case 0u: { return a + v; }
        case 1u: { return a - v; }
        case 2u: { return a * v; }
        case 3u: { return a / v; }
        default: {
            if v == 2.0 { return a * a; }
            return pow(a, v);
        }
    }
}

// u: [total, kind, mode, inner]; modes: 0 same shape, 1 x is a scalar, 2 b is a scalar,
// 3 b repeats over runs of `inner`, 4 x repeats over runs of `inner`.
@compute @workgroup_size(64)
fn binary(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
          @builtin(local_invocation_id) lid: vec3<u32>) {
    let i = linear_id(wid, nwg, lid);
    if i >= pu(0u) { return; }
    let inner = pu(3u);
    var ia = i;
    var ib = i;
    switch pu(2u) {
        case 1u: { ia = 0u; }
        case 2u: { ib = 0u; }
        case 3u: { ib = i / inner; }
        case 4u: { ia = i / inner; }
        default: {}
    }
    y[i] = binop(x[ia], b[ib], pu(1u));
}

// General broadcasting: source indices of x in idx[0..total], of b in idx[total..2 total].
@compute @workgroup_size(64)
fn binary_index(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                @builtin(local_invocation_id) lid: vec3<u32>) {
    let i = linear_id(wid, nwg, lid);
    let total = pu(0u);
    if i >= total { return; }
    y[i] = binop(x[idx[i]], b[idx[total + i]], pu(1u));
}

// u: [total, h, w, oh, ow, kh, kw, sh, sw, ph, pw]; padding never wins (as -inf).
@compute @workgroup_size(64)
fn maxpool(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
           @builtin(local_invocation_id) lid: vec3<u32>) {
    let i = linear_id(wid, nwg, lid);
    if i >= pu(0u) { return; }
    let h = pu(1u); let w = pu(2u); let oh = pu(3u); let ow = pu(4u);
    let ox = i % ow;
    let oy = (i / ow) % oh;
    let plane = i / (ow * oh);
    var m = -3.4028235e38;
    for (var ky = 0u; ky < pu(5u); ky++) {
        let iy = i32(oy * pu(7u) + ky) - i32(pu(9u));
        if iy < 0 || iy >= i32(h) { continue; }
        for (var kx = 0u; kx < pu(6u); kx++) {
            let ix = i32(ox * pu(8u) + kx) - i32(pu(10u));
            if ix < 0 || ix >= i32(w) { continue; }
            m = max(m, x[(plane * h + u32(iy)) * w + u32(ix)]);
        }
    }
    y[i] = m;
}

// u: [total, hw]: mean of each plane.
@compute @workgroup_size(64)
fn global_avg_pool(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                   @builtin(local_invocation_id) lid: vec3<u32>) {
    let i = linear_id(wid, nwg, lid);
    if i >= pu(0u) { return; }
    let hw = pu(1u);
    var s = 0.0;
    for (var k = 0u; k < hw; k++) {
        s += x[i * hw + k];
    }
    y[i] = s / f32(hw);
}

// One input of a concatenation: u: [total (of this input), inner (its axis.. size),
// out_inner (the output's), offset (of this input along the axis, times the inner stride)].
@compute @workgroup_size(64)
fn concat_part(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
               @builtin(local_invocation_id) lid: vec3<u32>) {
    let i = linear_id(wid, nwg, lid);
    if i >= pu(0u) { return; }
    let inner = pu(1u);
    y[(i / inner) * pu(2u) + pu(3u) + i % inner] = x[i];
}

// One output of a split: u: [total (of this output), inner (its axis.. size), in_inner, offset].
@compute @workgroup_size(64)
fn split_part(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
              @builtin(local_invocation_id) lid: vec3<u32>) {
    let i = linear_id(wid, nwg, lid);
    if i >= pu(0u) { return; }
    let inner = pu(1u);
    y[i] = x[(i / inner) * pu(2u) + pu(3u) + i % inner];
}

// Nearest resize of the last two axes: u: [total, h, w, oh, ow]; idx = source rows then columns.
@compute @workgroup_size(64)
fn resize_nearest(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                  @builtin(local_invocation_id) lid: vec3<u32>) {
    let i = linear_id(wid, nwg, lid);
    if i >= pu(0u) { return; }
    let h = pu(1u); let w = pu(2u); let oh = pu(3u); let ow = pu(4u);
    let ox = i % ow;
    let oy = (i / ow) % oh;
    let plane = i / (ow * oh);
    y[i] = x[(plane * h + idx[oy]) * w + idx[oh + ox]];
}

// y[i] = x[idx[i]] (transposes, slices, gathers). u: [total].
@compute @workgroup_size(64)
fn gather(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
          @builtin(local_invocation_id) lid: vec3<u32>) {
    let i = linear_id(wid, nwg, lid);
    if i >= pu(0u) { return; }
    y[i] = x[idx[i]];
}
