// Shi-Tomasi corners on the GPU, the twin of the response and non-maximum suppression in
// src/frontend/shi_tomasi.rs: Sobel gradients on the padded level (the border replicates the
// edge), their products summed over 3x3 in integers (exact, as the CPU's f32 sums are: every
// partial sum stays below 2^24), then the smaller eigenvalue in f32 with the CPU's formula.
// `nms` appends every 3x3 local maximum (non-strict, as the CPU) above `floor` inside the
// border to `cands`; the CPU applies the quality threshold, the mask around existing tracks
// and the grid-balanced selection to that short list.

struct Level {
    offset: u32,
    w: u32,
    h: u32,
    stride: u32,
};

struct Params {
    level: u32,    // index into `levels` of the image
    border: u32,   // candidates only in border <= x < w - border (same for y)
    capacity: u32, // length of `cands.items`
    floor: f32,    // candidates need a response above this
};

struct Candidates {
    count: atomic<u32>,
    pad0: u32,
    pad1: u32,
    pad2: u32,
    items: array<vec2<u32>>, // (x | y << 16, bitcast<u32>(response))
};

@group(0) @binding(0) var<storage, read> img: array<u32>;
@group(0) @binding(1) var<storage, read> levels: array<Level>;
@group(0) @binding(2) var<uniform> params: Params;
@group(0) @binding(3) var<storage, read_write> response: array<f32>;
@group(0) @binding(4) var<storage, read_write> cands: Candidates;

const PAD: i32 = 16;

fn pixel(l: Level, x: i32, y: i32) -> i32 {
    let i = l.offset + u32((y + PAD) * i32(l.stride) + x + PAD);
    return i32((img[i >> 2u] >> ((i & 3u) * 8u)) & 0xffu);
}

// Pass 1: the response of every pixel (0 on the outermost ring, as the CPU).
@compute @workgroup_size(8, 8)
fn main_response(@builtin(global_invocation_id) gid: vec3<u32>) {
    let l = levels[params.level];
    if (gid.x >= l.w || gid.y >= l.h) {
        return;
    }
    let x = i32(gid.x);
    let y = i32(gid.y);
    var r = 0.0;
    if (x > 0 && y > 0 && x < i32(l.w) - 1 && y < i32(l.h) - 1) {
        var p: array<i32, 25>;
        for (var j = 0; j < 5; j++) {
            for (var i = 0; i < 5; i++) {
                p[j * 5 + i] = pixel(l, x + i - 2, y + j - 2);
            }
        }
        var sxx = 0;
        var sxy = 0;
        var syy = 0;
        for (var cy = 1; cy < 4; cy++) {
            for (var cx = 1; cx < 4; cx++) {
                let m = (cy - 1) * 5 + cx;
                let c = cy * 5 + cx;
                let q = (cy + 1) * 5 + cx;
                let dx = (p[m + 1] - p[m - 1]) + 2 * (p[c + 1] - p[c - 1]) + (p[q + 1] - p[q - 1]);
                let dy = (p[q - 1] - p[m - 1]) + 2 * (p[q] - p[m]) + (p[q + 1] - p[m + 1]);
                sxx += dx * dx;
                sxy += dx * dy;
                syy += dy * dy;
            }
        }
        let a = 0.5 * f32(sxx);
        let b = f32(sxy);
        let c = 0.5 * f32(syy);
        r = a + c - sqrt((a - c) * (a - c) + b * b);
    }
    response[gid.y * l.w + gid.x] = r;
}

// Pass 2: 3x3 non-maximum suppression into the candidate list.
@compute @workgroup_size(8, 8)
fn main_nms(@builtin(global_invocation_id) gid: vec3<u32>) {
    let l = levels[params.level];
    let b = max(params.border, 2u);
    if (gid.x < b || gid.y < b || gid.x + b >= l.w || gid.y + b >= l.h) {
        return;
    }
    let w = l.w;
    let v = response[gid.y * w + gid.x];
    if (v <= params.floor) {
        return;
    }
    for (var yy = gid.y - 1u; yy <= gid.y + 1u; yy++) {
        for (var xx = gid.x - 1u; xx <= gid.x + 1u; xx++) {
            if (response[yy * w + xx] > v) {
                return;
            }
        }
    }
    let k = atomicAdd(&cands.count, 1u);
    if (k < params.capacity) {
        cands.items[k] = vec2<u32>(gid.x | (gid.y << 16u), bitcast<u32>(v));
    }
}
