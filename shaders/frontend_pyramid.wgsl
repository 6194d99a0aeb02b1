// Gaussian pyramid levels on the GPU, the twin of src/frontend/pyramid.rs: the same padded
// 8-bit layout (row stride w + 32, 16 px replicated border), the same (1 4 6 4 1)^2 / 256
// kernel with (s + 128) >> 8 rounding, in integer arithmetic so every level is bit-identical
// to the CPU's. One invocation writes one u32 word (four bytes) of a padded level, so no two
// invocations touch the same word; a dispatch covers that level of up to two cameras.

struct Level {
    offset: u32, // byte offset of the padded buffer in `img`, a multiple of 4
    w: u32,
    h: u32,
    stride: u32,
};

// One step: for each camera k < n_cams, level dst[k] from level src[k] (or, with from_raw, from
// the unpadded raw image at byte offset raw[k] of `raw`). words[k]: u32 words of level dst[k].
struct Step {
    dst0: u32,
    dst1: u32,
    src0: u32,
    src1: u32,
    raw0: u32,
    raw1: u32,
    words0: u32,
    words1: u32,
    from_raw: u32,
    n_cams: u32,
    pad0: u32,
    pad1: u32,
};

@group(0) @binding(0) var<storage, read> raw: array<u32>;
@group(0) @binding(1) var<storage, read_write> img: array<u32>;
@group(0) @binding(2) var<storage, read> levels: array<Level>;
@group(0) @binding(3) var<uniform> step: Step;

const PAD: i32 = 16;

fn raw_byte(i: u32) -> u32 {
    return (raw[i >> 2u] >> ((i & 3u) * 8u)) & 0xffu;
}

fn img_byte(i: u32) -> u32 {
    return (img[i >> 2u] >> ((i & 3u) * 8u)) & 0xffu;
}

// Source pixel (x, y) of a padded level (-PAD <= x, y within the border).
fn src_pixel(l: Level, x: i32, y: i32) -> u32 {
    return img_byte(l.offset + u32((y + PAD) * i32(l.stride) + x + PAD));
}

// The blurred, decimated value at (x, y) of the level below `s` (x, y inside the image).
fn blur(s: Level, x: i32, y: i32) -> u32 {
    var k = array<u32, 5>(1u, 4u, 6u, 4u, 1u);
    var acc = 0u;
    for (var j = 0; j < 5; j++) {
        var row = 0u;
        for (var i = 0; i < 5; i++) {
            row += k[i] * src_pixel(s, 2 * x + i - 2, 2 * y + j - 2);
        }
        acc += k[j] * row;
    }
    return (acc + 128u) >> 8u;
}

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x + gid.y * 65535u * 64u;
    var word = i;
    var cam = 0u;
    if (word >= step.words0) {
        word -= step.words0;
        cam = 1u;
        if (cam >= step.n_cams || word >= step.words1) {
            return;
        }
    }
    let d = levels[select(step.dst0, step.dst1, cam == 1u)];
    let s = levels[select(step.src0, step.src1, cam == 1u)];
    let raw_at = select(step.raw0, step.raw1, cam == 1u);
    let size = d.stride * (d.h + 2u * u32(PAD));
    var packed = 0u;
    for (var b = 0u; b < 4u; b++) {
        let idx = word * 4u + b;
        if (idx >= size) {
            break; // alignment bytes after the level stay 0
        }
        // Replicated border: a border byte takes the value of the nearest image pixel.
        let x = clamp(i32(idx % d.stride) - PAD, 0, i32(d.w) - 1);
        let y = clamp(i32(idx / d.stride) - PAD, 0, i32(d.h) - 1);
        var v = 0u;
        if (step.from_raw != 0u) {
            v = raw_byte(raw_at + u32(y) * d.w + u32(x));
        } else {
            v = blur(s, x, y);
        }
        packed |= v << (b * 8u);
    }
    img[(d.offset >> 2u) + word] = packed;
}
