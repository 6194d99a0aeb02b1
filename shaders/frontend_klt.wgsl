// Pyramidal Lucas-Kanade, one invocation per tracking job: the GPU twin of
// src/frontend/klt.rs (same window corner, same tpatch gradients, same stopping rules), so the
// CPU and GPU paths agree to float rounding. Images are padded 8-bit pyramid levels (the CPU's
// layout, uploaded or built by frontend_pyramid.wgsl), four pixels per u32.
//
// A job either starts at its own point or is chained: it starts where another job's forward
// result landed, if that job passed its forward-backward check (stereo matching of the features
// just tracked, in the same submit). `main` and `main_back` run either the plain or the chained
// jobs, as `params.chained` says; each phase is a dispatch of its own (two pipelines, not four:
// lavapipe takes seconds to compile each).

struct Level {
    offset: u32, // byte offset of the padded buffer in `img`
    w: u32,
    h: u32,
    stride: u32,
};

struct Job {
    src: u32, // index of level 0 of the template's pyramid in `levels`
    dst: u32, // index of level 0 of the target's pyramid
    px: f32,
    py: f32,
    gx: f32,
    gy: f32,
    back: u32, // 1: also track the result back from dst to src, starting at p
    seed: u32, // NO_SEED, or the job whose checked forward result is this job's start
};

struct Params {
    win: u32,
    top: u32, // highest level used
    max_iter: u32,
    n_jobs: u32,
    eps: f32,
    min_eig: f32,
    fb2: f32, // a seed's back-tracked point must land within sqrt(fb2) px of its start
    chained: u32, // this dispatch runs the chained jobs (else the plain ones)
};

struct Out {
    x: f32,
    y: f32,
    bx: f32,
    by: f32,
    ok: u32, // bit 0: forward tracked, bit 1: back-tracked
    pad0: u32,
    pad1: u32,
    pad2: u32,
};

@group(0) @binding(0) var<storage, read> img: array<u32>;
@group(0) @binding(1) var<storage, read> levels: array<Level>;
@group(0) @binding(2) var<storage, read> jobs: array<Job>;
@group(0) @binding(3) var<uniform> params: Params;
@group(0) @binding(4) var<storage, read_write> results: array<Out>;
// Per-job template storage (values, gradients, interpolated patch), SCRATCH floats per job.
// Not private arrays: drivers that lower dynamically indexed private arrays to selects
// (llvmpipe) took minutes to compile them and ran them slowly; real GPUs spill them to the
// same kind of memory anyway.
@group(0) @binding(5) var<storage, read_write> scratch: array<f32>;

const PAD: i32 = 16;
const NO_SEED: u32 = 0xffffffffu;
const LANES: u32 = 8u;
const MAX_WIN: u32 = 31u;

const TV: u32 = 0u;
const TGX: u32 = 961u;
const TGY: u32 = 1922u;
const TPATCH: u32 = 2883u;
const SCRATCH: u32 = 3972u; // 3 * 31 * 31 + 33 * 33
var<private> base: u32;

fn pixel(l: Level, x: i32, y: i32) -> f32 {
    let i = l.offset + u32((y + PAD) * i32(l.stride) + x + PAD);
    return f32((img[i >> 2u] >> ((i & 3u) * 8u)) & 0xffu);
}

fn fits(l: Level, x0: i32, y0: i32, win: u32) -> bool {
    let p = PAD - 1;
    let read = i32(((win + LANES - 1u) / LANES) * LANES + 1u);
    return x0 >= -p && y0 >= -p && x0 + read < i32(l.w) + p && y0 + i32(win) + 1 < i32(l.h) + p;
}

struct Corner {
    x0: i32,
    y0: i32,
    w: vec4<f32>,
};

fn corner(c: vec2<f32>, win: u32) -> Corner {
    let half = f32(win / 2u);
    let p = c - vec2<f32>(half, half);
    let f0 = floor(p);
    let fr = p - f0;
    let w = vec4<f32>((1.0 - fr.x) * (1.0 - fr.y), fr.x * (1.0 - fr.y), (1.0 - fr.x) * fr.y, fr.x * fr.y);
    return Corner(i32(f0.x), i32(f0.y), w);
}

fn bilinear(l: Level, x: i32, y: i32, w: vec4<f32>) -> f32 {
    return w.x * pixel(l, x, y) + w.y * pixel(l, x + 1, y) + w.z * pixel(l, x, y + 1) + w.w * pixel(l, x + 1, y + 1);
}

// Fills the template; returns (a11, a12, a22, ok).
fn sample_template(l: Level, c: vec2<f32>, win: u32) -> vec4<f32> {
    let k = corner(c, win);
    if (!fits(l, k.x0 - 1, k.y0 - 1, win + 2u)) {
        return vec4<f32>(0.0, 0.0, 0.0, 0.0);
    }
    let side = win + 2u;
    for (var r = 0u; r < side; r++) {
        for (var q = 0u; q < side; q++) {
            scratch[base + TPATCH + r * side + q] = bilinear(l, k.x0 - 1 + i32(q), k.y0 - 1 + i32(r), k.w);
        }
    }
    var a = vec3<f32>(0.0, 0.0, 0.0);
    for (var r = 0u; r < win; r++) {
        for (var q = 0u; q < win; q++) {
            let m0 = scratch[base + TPATCH + r * side + q];
            let m1 = scratch[base + TPATCH + r * side + q + 1u];
            let m2 = scratch[base + TPATCH + r * side + q + 2u];
            let c0 = scratch[base + TPATCH + (r + 1u) * side + q];
            let c1 = scratch[base + TPATCH + (r + 1u) * side + q + 1u];
            let c2 = scratch[base + TPATCH + (r + 1u) * side + q + 2u];
            let q0 = scratch[base + TPATCH + (r + 2u) * side + q];
            let q1 = scratch[base + TPATCH + (r + 2u) * side + q + 1u];
            let q2 = scratch[base + TPATCH + (r + 2u) * side + q + 2u];
            let gx = (1.0 / 32.0) * (3.0 * (m2 - m0) + 10.0 * (c2 - c0) + 3.0 * (q2 - q0));
            let gy = (1.0 / 32.0) * (3.0 * (q0 - m0) + 10.0 * (q1 - m1) + 3.0 * (q2 - m2));
            scratch[base + TV + r * win + q] = c1;
            scratch[base + TGX + r * win + q] = gx;
            scratch[base + TGY + r * win + q] = gy;
            a += vec3<f32>(gx * gx, gx * gy, gy * gy);
        }
    }
    return vec4<f32>(a, 1.0);
}

// Gauss-Newton right-hand side at p; (b1, b2, ok).
fn mismatch(l: Level, p: vec2<f32>, win: u32) -> vec3<f32> {
    let k = corner(p, win);
    if (!fits(l, k.x0, k.y0, win)) {
        return vec3<f32>(0.0, 0.0, 0.0);
    }
    var b = vec2<f32>(0.0, 0.0);
    for (var r = 0u; r < win; r++) {
        for (var q = 0u; q < win; q++) {
            let d = bilinear(l, k.x0 + i32(q), k.y0 + i32(r), k.w) - scratch[base + TV + r * win + q];
            b += d * vec2<f32>(scratch[base + TGX + r * win + q], scratch[base + TGY + r * win + q]);
        }
    }
    return vec3<f32>(b, 1.0);
}

// Tracks p from pyramid `src` into `dst` starting at `guess`: (x, y, ok).
fn track(src: u32, dst: u32, p: vec2<f32>, guess: vec2<f32>) -> vec3<f32> {
    let win = params.win;
    let top = params.top;
    let area = f32(win * win);
    var q = guess * (1.0 / f32(1u << top));
    var failed = false;
    var li = i32(top);
    loop {
        if (li < 0 || failed) {
            break;
        }
        let level = u32(li);
        let s = 1.0 / f32(1u << level);
        let lp = levels[src + level];
        let ln = levels[dst + level];
        let a = sample_template(lp, p * s, win);
        let det = a.x * a.z - a.y * a.y;
        let min_eig = (a.x + a.z - sqrt((a.x - a.z) * (a.x - a.z) + 4.0 * a.y * a.y)) / (2.0 * area);
        let skip = a.w == 0.0 || min_eig < params.min_eig || det < 1.1920929e-7;
        if (skip) {
            if (level == 0u) {
                failed = true;
            }
        } else {
            let inv_det = 1.0 / det;
            var prev_step = vec2<f32>(0.0, 0.0);
            for (var it = 0u; it < params.max_iter; it++) {
                let b = mismatch(ln, q, win);
                if (b.z == 0.0) {
                    if (level == 0u) {
                        failed = true;
                    }
                    break;
                }
                let step = vec2<f32>(-(a.z * b.x - a.y * b.y) * inv_det, -(a.x * b.y - a.y * b.x) * inv_det);
                q = q + step;
                if (dot(step, step) <= params.eps * params.eps) {
                    break;
                }
                if (it > 0u && abs(step.x + prev_step.x) < 0.01 && abs(step.y + prev_step.y) < 0.01) {
                    q = q - 0.5 * step;
                    break;
                }
                prev_step = step;
            }
        }
        if (level > 0u) {
            q = q * 2.0;
        }
        li = li - 1;
    }
    let l0 = levels[dst];
    let inside = q.x >= 0.0 && q.y >= 0.0 && q.x <= f32(l0.w - 1u) && q.y <= f32(l0.h - 1u);
    return vec3<f32>(q, select(0.0, 1.0, inside && !failed));
}

// The start of job j: its own point, or its seed's checked forward result; (x, y, ok).
fn origin(job: Job) -> vec3<f32> {
    if (job.seed == NO_SEED) {
        return vec3<f32>(job.px, job.py, 1.0);
    }
    let s = results[job.seed];
    let sj = jobs[job.seed];
    let d = vec2<f32>(s.bx - sj.px, s.by - sj.py);
    let ok = s.ok == 3u && dot(d, d) <= params.fb2;
    return vec3<f32>(s.x, s.y, select(0.0, 1.0, ok));
}

// Forward pass of job j (a no-op unless its kind is `chained`).
fn forward(j: u32, chained: bool) {
    if (j >= params.n_jobs) {
        return;
    }
    let job = jobs[j];
    if ((job.seed != NO_SEED) != chained) {
        return;
    }
    base = j * SCRATCH;
    var out = Out(0.0, 0.0, 0.0, 0.0, 0u, 0u, 0u, 0u);
    let o = origin(job);
    if (o.z != 0.0) {
        var guess = vec2<f32>(job.gx, job.gy);
        if (chained) {
            guess = o.xy;
        }
        let r = track(job.src, job.dst, o.xy, guess);
        if (r.z != 0.0) {
            out.x = r.x;
            out.y = r.y;
            out.ok = 1u;
        }
    }
    results[j] = out;
}

// Back-check of job j: its forward result tracked back, starting at its origin. One track per
// invocation: llvmpipe miscompiled a shader that ran both passes in one invocation (the second
// track stopped after one level).
fn backward(j: u32, chained: bool) {
    if (j >= params.n_jobs) {
        return;
    }
    let job = jobs[j];
    if ((job.seed != NO_SEED) != chained) {
        return;
    }
    var out = results[j];
    if (job.back == 0u || out.ok == 0u) {
        return;
    }
    base = j * SCRATCH;
    let o = origin(job);
    let r = track(job.dst, job.src, vec2<f32>(out.x, out.y), o.xy);
    if (r.z != 0.0) {
        out.bx = r.x;
        out.by = r.y;
        out.ok = 3u;
    }
    results[j] = out;
}

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    forward(gid.x, params.chained != 0u);
}

@compute @workgroup_size(64)
fn main_back(@builtin(global_invocation_id) gid: vec3<u32>) {
    backward(gid.x, params.chained != 0u);
}
