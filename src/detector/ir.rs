//! The plan's intermediate representation: the runtime values, the kernel steps and their
//! parameters, and the limits of the kernels that run them.
//!
//! The planner ([`super::plan`]) produces these and the engines ([`super::engine`],
//! [`super::gpu_engine`]) and [`super::kernels`] consume them; keeping them here lets the kernels
//! and the planner both depend on one description instead of on each other.

use super::activation::Act;

/// Index of a runtime value in a plan's `values`.
pub type ValueId = usize;

/// Widest input row the max-pooling kernel handles (the planner rejects wider inputs).
pub const MAX_POOL_WIDTH: usize = 4096;

/// Highest rank the general transpose kernel handles (the planner rejects higher ranks).
pub const MAX_RANK: usize = 8;

/// A tensor the engine holds at run time.
#[derive(Clone, Debug)]
pub struct Value {
    pub name: String,
    pub shape: Vec<usize>,
    /// Data of a constant that a runtime step reads (not a buffer).
    pub init: Option<Vec<f32>>,
}

impl Value {
    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// Columns per packed panel of a convolution's GEMM right-hand side (the AVX2 kernel's
/// register block, `microkernel_avx2::NR`); tiles are sized in whole panels.
pub const PACK_COLS: usize = 16;

/// Floats of slack in a packed tile's scratch, so its panels can start on a 64-byte line.
pub const PACK_ALIGN_SLACK: usize = 16;

/// A convolution with its weights, geometry and fused activation.
#[derive(Clone, Debug)]
pub struct ConvParams {
    pub n: usize,
    pub cin: usize,
    pub h: usize,
    pub w: usize,
    pub cout: usize,
    pub oh: usize,
    pub ow: usize,
    pub kh: usize,
    pub kw: usize,
    pub sh: usize,
    pub sw: usize,
    /// Top and left padding (bottom/right are implied by `oh`, `ow`).
    pub ph: usize,
    pub pw: usize,
    pub dh: usize,
    pub dw: usize,
    pub group: usize,
    /// `[cout, cin / group, kh, kw]`, row-major.
    pub weight: Vec<f32>,
    /// `[cout]` (zeros without a bias input).
    pub bias: Vec<f32>,
    pub act: Act,
}

impl ConvParams {
    /// Rows of the im2col matrix of one group.
    pub fn k_per_group(&self) -> usize {
        self.cin / self.group * self.kh * self.kw
    }

    /// Whether the input can be used as the GEMM's right-hand side directly.
    pub fn is_pointwise(&self) -> bool {
        self.kh == 1
            && self.kw == 1
            && self.sh == 1
            && self.sw == 1
            && self.ph == 0
            && self.pw == 0
            && self.oh == self.h
            && self.ow == self.w
    }

    pub fn is_depthwise(&self) -> bool {
        self.group > 1 && self.group == self.cin && self.cout == self.cin
    }

    /// Output columns per tile: the im2col block (`cin * kh * kw` rows) stays near 512 KiB so
    /// it and the output tile live in L2 while the GEMM reads them.
    pub fn tile_cols(&self) -> usize {
        let k = (self.cin * self.kh * self.kw).max(1);
        let ohw = (self.oh * self.ow).max(1);
        (131_072 / k).clamp(256, 4096).min(ohw)
    }

    /// Output columns per tile on the packed AVX2 path, whole panels: the packed block stays
    /// near 512 KiB (32, 64 and 128 KiB measured no faster on a 512 KiB-L2 EPYC: the GEMM
    /// streams the panels once per `KC` block, and smaller tiles cost their set-up).
    pub fn packed_tile_cols(&self) -> usize {
        let k = self.k_per_group().max(1);
        let ohw = (self.oh * self.ow).max(1);
        (131_072 / k)
            .clamp(64, 4096)
            .div_ceil(PACK_COLS)
            .saturating_mul(PACK_COLS)
            .min(ohw)
    }

    /// Floats of one group's packed panels for a tile of [`Self::packed_tile_cols`] columns.
    pub fn packed_len(&self) -> usize {
        self.k_per_group() * self.packed_tile_cols().div_ceil(PACK_COLS) * PACK_COLS
    }

    /// Scratch floats one thread's tile needs (0 for depthwise): the larger of the im2col
    /// tile (all groups, unless pointwise) and one group's packed panels plus an im2col row
    /// (the AVX2 path packs pointwise inputs too).
    pub fn scratch_len(&self) -> usize {
        if self.is_depthwise() {
            return 0;
        }
        let nb = self.tile_cols();
        let im2col = if self.is_pointwise() {
            0
        } else {
            self.cin * self.kh * self.kw * nb
        };
        let row = self.packed_tile_cols().div_ceil(PACK_COLS) * PACK_COLS;
        im2col.max(PACK_ALIGN_SLACK + self.packed_len() + row)
    }
}

/// Max pooling geometry (NCHW).
#[derive(Clone, Debug)]
pub struct PoolParams {
    pub kh: usize,
    pub kw: usize,
    pub sh: usize,
    pub sw: usize,
    pub ph: usize,
    pub pw: usize,
}

/// Elementwise binary operators.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum BinKind {
    Add,
    Sub,
    Mul,
    Div,
    Pow,
}

impl BinKind {
    pub fn apply(self, a: f32, b: f32) -> f32 {
        match self {
            BinKind::Add => a + b,
            BinKind::Sub => a - b,
            BinKind::Mul => a * b,
            BinKind::Div => a / b,
            BinKind::Pow => {
                if b == 2.0 {
                    a * a
                } else {
                    a.powf(b)
                }
            }
        }
    }
}

/// How the two inputs of a binary step line up with its output.
#[derive(Clone, Debug)]
pub enum Bcast {
    Same,
    /// The first input has one element.
    ScalarA,
    /// The second input has one element.
    ScalarB,
    /// The second input holds one value per run of `inner` consecutive outputs (the first input
    /// has the output's shape): a `[n, c, 1, 1]` channel gate on `[n, c, h, w]`, as
    /// squeeze-and-excitation multiplies, without an index per element.
    RepeatB(usize),
    /// As `RepeatB` with the roles of the inputs swapped.
    RepeatA(usize),
    /// General numpy broadcasting: source index of each output element, per input.
    Index(Vec<u32>, Vec<u32>),
}

/// What a step computes.
#[derive(Clone, Debug)]
pub enum Op {
    Conv(Box<ConvParams>),
    Act(Act),
    Binary {
        kind: BinKind,
        bcast: Bcast,
    },
    MaxPool(PoolParams),
    /// Mean over everything after the first two axes (`[n, c, ...] -> [n, c, 1, ...]`).
    GlobalAvgPool,
    /// Nearest-neighbour resize of the last two axes: source row of each output row, source
    /// column of each output column.
    ResizeNearest {
        rows: Vec<u32>,
        cols: Vec<u32>,
    },
    Concat {
        axis: usize,
    },
    Split {
        axis: usize,
    },
    /// `batched`: the same permutation seen as `[b, r, c] -> [b, c, r]` when it is one (the
    /// Detect head's `(0, 1, 3, 4, 2)` is), run as a cache-blocked 2-D transpose.
    Transpose {
        perm: Vec<usize>,
        batched: Option<(usize, usize, usize)>,
    },
    /// Output element `i` = input element `index[i]` (Slice, Gather).
    Gather {
        index: Vec<u32>,
    },
    /// Same elements, new shape (Reshape, Flatten, Squeeze, Unsqueeze, Identity).
    Copy,
}

impl Op {
    pub fn kind(&self) -> String {
        match self {
            Op::Conv(c) if c.act != Act::None => format!("Conv+{}", c.act.name()),
            Op::Conv(_) => "Conv".into(),
            Op::Act(a) => a.name().into(),
            Op::Binary { kind, .. } => format!("{kind:?}"),
            Op::MaxPool(_) => "MaxPool".into(),
            Op::GlobalAvgPool => "GlobalAveragePool".into(),
            Op::ResizeNearest { .. } => "Resize".into(),
            Op::Concat { .. } => "Concat".into(),
            Op::Split { .. } => "Split".into(),
            Op::Transpose { .. } => "Transpose".into(),
            Op::Gather { .. } => "Gather".into(),
            Op::Copy => "Copy".into(),
        }
    }
}

/// One kernel call.
#[derive(Clone, Debug)]
pub struct Step {
    /// The ONNX node's name (the first node of a fused group).
    pub name: String,
    pub op: Op,
    pub inputs: Vec<ValueId>,
    pub outputs: Vec<ValueId>,
}

/// Where a value's data lives while the engine runs.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Slot {
    /// Plan-time constant (`Value::init`).
    Const,
    /// Engine buffer `i`, shared with values whose lifetimes do not overlap.
    Buf(usize),
    /// Never read (a value a fusion made dead).
    Unused,
}
