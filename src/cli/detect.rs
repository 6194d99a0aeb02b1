//! `rpeod detect`, `rpeod detect-bench` and `rpeod model-info`: the YOLOv5 detector on images,
//! its latency, and what the planner made of a model.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context as _;
use prost::Message as _;
use rpeod::detector::arch_spec::ArchSpec;
use rpeod::detector::gpu_engine::GpuEngine;
use rpeod::detector::graph_builder::Weights;
use rpeod::detector::ir::Op;
use rpeod::detector::plan::Plan;
use rpeod::detector::yolo::{draw_detections, load_image};
use rpeod::detector::yznet::{self, BuiltModel};
use rpeod::detector::{Detector, DetectorOptions, Engine, PlanOptions};
use rpeod::gpu::GpuContext;

use super::{Context, print_json};

/// Where inference runs.
#[derive(Clone, Copy, Debug, PartialEq, clap::ValueEnum)]
pub enum Backend {
    Cpu,
    /// wgpu (the adapter from `WGPU_BACKEND` etc.); an error without one, never a silent
    /// fallback to the CPU.
    Gpu,
}

/// The GPU for `--backend gpu`.
fn gpu_context() -> anyhow::Result<GpuContext> {
    GpuContext::new().context("--backend gpu needs a GPU adapter")
}

#[derive(clap::Args)]
pub struct Args {
    /// ONNX model (a YOLOv5 export: input 1x3xSxS, output [1, n, 5 + classes]).
    #[arg(long, value_name = "FILE")]
    pub model: PathBuf,
    /// Minimum confidence (objectness x class score).
    #[arg(long, default_value_t = 0.25)]
    pub conf: f32,
    /// NMS IoU threshold.
    #[arg(long, default_value_t = 0.45)]
    pub iou: f32,
    /// Most detections kept per image.
    #[arg(long, default_value_t = 300)]
    pub max_det: usize,
    /// Network input size (square letterbox).
    #[arg(long, default_value_t = 640)]
    pub size: usize,
    /// Worker threads (0: all cores).
    #[arg(long, default_value_t = 0)]
    pub threads: usize,
    #[arg(long, value_enum, default_value_t = Backend::Cpu)]
    pub backend: Backend,
    /// Print one JSON object per image: {"image": path, "detections": [[x1,y1,x2,y2,score,class], ...]}.
    #[arg(long)]
    pub json: bool,
    /// Write annotated copies (PNG) of the images to this folder.
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
    /// Images, or folders of .jpg/.jpeg/.png images (sorted by name).
    #[arg(required = true, value_name = "IMAGE_OR_DIR")]
    pub inputs: Vec<PathBuf>,
}

fn is_image(p: &Path) -> bool {
    p.extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| matches!(e.to_ascii_lowercase().as_str(), "jpg" | "jpeg" | "png"))
}

/// Expands folders into their image files.
fn collect_images(inputs: &[PathBuf]) -> anyhow::Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    for p in inputs {
        if p.is_dir() {
            let mut files: Vec<PathBuf> = std::fs::read_dir(p)
                .with_context(|| format!("cannot list {}", p.display()))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|f| f.is_file() && is_image(f))
                .collect();
            files.sort();
            anyhow::ensure!(
                !files.is_empty(),
                "{}: no .jpg/.jpeg/.png images",
                p.display()
            );
            out.extend(files);
        } else {
            out.push(p.clone());
        }
    }
    Ok(out)
}

/// Class names from `coco.names` beside the model, if present.
fn class_names(model: &Path) -> Vec<String> {
    let names = model.with_file_name("coco.names");
    std::fs::read_to_string(names)
        .map(|s| s.lines().map(|l| l.trim().to_string()).collect())
        .unwrap_or_default()
}

fn check_options(conf: f32, iou: f32, size: usize) -> anyhow::Result<()> {
    anyhow::ensure!((0.0..=1.0).contains(&conf), "--conf must be within [0, 1]");
    anyhow::ensure!((0.0..=1.0).contains(&iou), "--iou must be within [0, 1]");
    anyhow::ensure!(
        size >= 32 && size % 32 == 0,
        "--size must be a positive multiple of 32"
    );
    Ok(())
}

pub fn run(_ctx: &Context, args: Args) -> anyhow::Result<()> {
    check_options(args.conf, args.iou, args.size)?;
    let images = collect_images(&args.inputs)?;
    let opts = DetectorOptions {
        conf: args.conf,
        iou: args.iou,
        max_det: args.max_det,
        size: args.size,
        threads: args.threads,
    };
    let mut det = Detector::from_file(&args.model, opts).with_context(|| {
        format!(
            "cannot plan the model {} for a {s}x{s} input (exports with a fixed size only run at it)",
            args.model.display(),
            s = args.size
        )
    })?;
    if args.backend == Backend::Gpu {
        det.use_gpu(gpu_context()?)?;
    }
    let names = class_names(&args.model);
    if let Some(dir) = &args.out {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    }
    for path in images {
        let mut img = load_image(&path)?;
        let t = Instant::now();
        let dets = det
            .detect(&img)
            .with_context(|| format!("detection failed on {}", path.display()))?;
        let ms = t.elapsed().as_secs_f64() * 1e3;
        if args.json {
            let rows: Vec<[f64; 6]> = dets
                .iter()
                .map(|d| {
                    [
                        d.x1 as f64,
                        d.y1 as f64,
                        d.x2 as f64,
                        d.y2 as f64,
                        d.score as f64,
                        d.class as f64,
                    ]
                })
                .collect();
            print_json(
                &serde_json::json!({"image": path.display().to_string(), "detections": rows}),
            )?;
        } else {
            println!("{}: {} detections ({ms:.1} ms)", path.display(), dets.len());
            for d in &dets {
                let name = names.get(d.class).map_or("?", String::as_str);
                println!(
                    "  {name:>14} ({:>2}) {:.3}  [{:.1}, {:.1}, {:.1}, {:.1}]",
                    d.class, d.score, d.x1, d.y1, d.x2, d.y2
                );
            }
        }
        if let Some(dir) = &args.out {
            draw_detections(&mut img, &dets);
            let stem = path
                .file_stem()
                .map_or("image".into(), |s| s.to_string_lossy().into_owned());
            let file = dir.join(format!("{stem}.png"));
            img.save(&file)
                .with_context(|| format!("cannot write {}", file.display()))?;
        }
    }
    Ok(())
}

/// A model built from the architecture spec instead of an ONNX file.
#[derive(clap::Args)]
pub struct ArchArgs {
    /// Build this architecture from the spec (yznet, yznet-yolov5, yznet-yolov5-tiny) instead
    /// of loading --model.
    #[arg(long, value_name = "NAME", conflicts_with = "model")]
    pub arch: Option<String>,
    /// Architecture spec (default: the embedded data/yznet.toml).
    #[arg(long, value_name = "FILE", requires = "arch")]
    pub spec: Option<PathBuf>,
    /// Weights for --arch from a safetensors file (tensor names = initializer names); default:
    /// seeded random weights.
    #[arg(long, value_name = "FILE", requires = "arch")]
    pub weights: Option<PathBuf>,
    /// Seed of the random weights.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

impl ArchArgs {
    /// Builds `--arch` for a square `size` (`None`: the architecture's default).
    fn build(&self, size: Option<usize>) -> anyhow::Result<Option<BuiltModel>> {
        let Some(arch) = &self.arch else {
            return Ok(None);
        };
        let spec = match &self.spec {
            Some(p) => ArchSpec::load(p)?,
            None => ArchSpec::builtin(),
        };
        let mut weights = match &self.weights {
            Some(p) => Weights::from_safetensors(p)?,
            None => Weights::random(self.seed),
        };
        let built = yznet::build(&spec, arch, size, &mut weights)
            .with_context(|| format!("cannot build the architecture `{arch}`"))?;
        weights.check_all_used()?;
        Ok(Some(built))
    }
}

/// The engine for `--model FILE` or `--arch NAME` at `size`.
fn load_engine(
    model: Option<&Path>,
    arch: &ArchArgs,
    size: Option<usize>,
    threads: usize,
) -> anyhow::Result<(Engine, Option<BuiltModel>)> {
    let opts = PlanOptions {
        input_hw: size.map(|s| (s, s)),
    };
    if let Some(built) = arch.build(size)? {
        let plan = Plan::new(&built.model, &opts).with_context(|| {
            format!(
                "cannot plan the built architecture `{}`",
                arch.arch.as_deref().unwrap_or("")
            )
        })?;
        return Ok((Engine::new(plan, threads)?, Some(built)));
    }
    let model = model.context("give --model FILE or --arch NAME")?;
    let e = Engine::from_file(model, &opts, threads).with_context(|| match size {
        Some(s) => format!(
            "cannot plan the model {} for a {s}x{s} input (exports with a fixed size only run at it)",
            model.display()
        ),
        None => format!("cannot load the model {}", model.display()),
    })?;
    Ok((e, None))
}

#[derive(clap::Args)]
pub struct BenchArgs {
    /// ONNX model (a YOLOv5 export); or --arch to build one.
    #[arg(long, value_name = "FILE", required_unless_present = "arch")]
    pub model: Option<PathBuf>,
    #[command(flatten)]
    pub arch: ArchArgs,
    /// Input size (the model must support it).
    #[arg(long, default_value_t = 640)]
    pub size: usize,
    /// Worker threads (0: all cores).
    #[arg(long, default_value_t = 0)]
    pub threads: usize,
    /// Timed runs (after 3 warm-up runs).
    #[arg(long, default_value_t = 30)]
    pub iters: usize,
    #[arg(long, value_enum, default_value_t = Backend::Cpu)]
    pub backend: Backend,
    /// Print one JSON object.
    #[arg(long)]
    pub json: bool,
    /// Also print the slowest steps (mean ms per run) on stderr.
    #[arg(long)]
    pub profile: bool,
    /// How many steps `--profile` lists.
    #[arg(long, default_value_t = 15)]
    pub profile_top: usize,
    /// Write the first output of the last run as raw little-endian f32 (its shape is in the
    /// JSON), for parity checks against another runtime on the same input.
    #[arg(long, value_name = "FILE")]
    pub save_output: Option<PathBuf>,
}

pub fn bench(_ctx: &Context, args: BenchArgs) -> anyhow::Result<()> {
    anyhow::ensure!(args.iters > 0, "--iters must be positive");
    anyhow::ensure!(
        !(args.profile && args.backend == Backend::Gpu),
        "--profile times CPU steps; it is not available with --backend gpu"
    );
    anyhow::ensure!(args.size > 0, "--size must be positive");
    let (mut e, _) = load_engine(
        args.model.as_deref(),
        &args.arch,
        Some(args.size),
        args.threads,
    )?;
    let model_name = match (&args.arch.arch, &args.model) {
        (Some(a), _) => a.clone(),
        (None, Some(m)) => m.display().to_string(),
        (None, None) => String::new(),
    };
    for (i, x) in e.input_mut().iter_mut().enumerate() {
        *x = ((i as u64 * 7919) % 256) as f32 / 255.0;
    }
    // The GPU engine runs the same plan; the CPU engine's input buffer holds the input.
    let mut gpu = match args.backend {
        Backend::Cpu => None,
        Backend::Gpu => {
            let ctx = gpu_context()?;
            let g = GpuEngine::new(&ctx, e.plan().clone())?;
            Some((ctx, g))
        }
    };
    let mut once = |e: &mut Engine| -> anyhow::Result<()> {
        match &mut gpu {
            Some((ctx, g)) => g.run(ctx, e.input_mut())?,
            None => e.run(),
        }
        Ok(())
    };
    for _ in 0..3 {
        once(&mut e)?;
    }
    let mut ms = Vec::with_capacity(args.iters);
    for _ in 0..args.iters {
        let t = Instant::now();
        once(&mut e)?;
        ms.push(t.elapsed().as_secs_f64() * 1e3);
    }
    ms.sort_by(f64::total_cmp);
    if args.profile {
        let mut times = vec![0.0; e.plan().steps.len()];
        for _ in 0..args.iters {
            e.run_timed(&mut times);
        }
        let mut order: Vec<usize> = (0..times.len()).collect();
        order.sort_by(|&a, &b| times[b].total_cmp(&times[a]));
        let total: f64 = times.iter().sum();
        for &i in order.iter().take(args.profile_top) {
            let s = &e.plan().steps[i];
            let detail = match &s.op {
                Op::Conv(c) => format!(
                    "k{}x{} s{} {}->{} {}x{}",
                    c.kh, c.kw, c.sh, c.cin, c.cout, c.oh, c.ow
                ),
                _ => String::new(),
            };
            eprintln!(
                "{:>7.3} ms {:>5.1}%  {:<10} {:<28} {}",
                times[i] * 1e3 / args.iters as f64,
                100.0 * times[i] / total,
                s.op.kind(),
                detail,
                s.name
            );
        }
    }
    let out0 = match &gpu {
        Some((_, g)) => g.output(0),
        None => e.output(0),
    };
    let output_shape = out0.map(|(_, s)| s.to_vec()).unwrap_or_default();
    if let (Some(path), Some((y, _))) = (&args.save_output, out0) {
        let bytes: Vec<u8> = y.iter().flat_map(|v| v.to_le_bytes()).collect();
        std::fs::write(path, bytes).with_context(|| format!("cannot write {}", path.display()))?;
    }
    let pick = |q: f64| ms[((ms.len() - 1) as f64 * q).round() as usize];
    let (median, p95, min) = (pick(0.5), pick(0.95), ms[0]);
    if args.json {
        print_json(&serde_json::json!({
            "model": model_name,
            "size": args.size,
            "threads": e.threads(),
            "iters": args.iters,
            "backend": if gpu.is_some() { "gpu" } else { "cpu" },
            "device": gpu.as_ref().map(|(c, _)| c.info.name.clone()),
            "ms_median": median,
            "ms_p95": p95,
            "ms_min": min,
            "output_shape": output_shape,
        }))
    } else {
        println!(
            "{} at {}x{}, {} threads, {} runs: median {median:.2} ms, p95 {p95:.2} ms, min {min:.2} ms",
            model_name,
            args.size,
            args.size,
            e.threads(),
            args.iters
        );
        Ok(())
    }
}

#[derive(clap::Args)]
pub struct InfoArgs {
    /// ONNX model to plan; or --arch to build one.
    #[arg(long, value_name = "FILE", required_unless_present = "arch")]
    pub model: Option<PathBuf>,
    #[command(flatten)]
    pub arch: ArchArgs,
    /// With --arch: also write the built graph (with its weights) as an ONNX file.
    #[arg(long, value_name = "FILE", requires = "arch")]
    pub save_onnx: Option<PathBuf>,
    /// Input size to plan for (default: the model's own).
    #[arg(long)]
    pub size: Option<usize>,
    /// Print one JSON object.
    #[arg(long)]
    pub json: bool,
}

pub fn info(_ctx: &Context, args: InfoArgs) -> anyhow::Result<()> {
    let (e, built) = load_engine(args.model.as_deref(), &args.arch, args.size, 1)?;
    if let (Some(path), Some(b)) = (&args.save_onnx, &built) {
        std::fs::write(path, b.model.encode_to_vec())
            .with_context(|| format!("cannot write {}", path.display()))?;
    }
    let model_name = match (&args.arch.arch, &args.model) {
        (Some(a), _) => a.clone(),
        (None, Some(m)) => m.display().to_string(),
        (None, None) => String::new(),
    };
    let plan = e.plan();
    let st = &plan.stats;
    let shape = |id: usize| plan.values[id].shape.clone();
    let layers: Vec<serde_json::Value> = plan
        .steps
        .iter()
        .map(|s| {
            let detail = match &s.op {
                Op::Conv(c) => format!(
                    "k{}x{} s{} g{} {}->{}",
                    c.kh, c.kw, c.sh, c.group, c.cin, c.cout
                ),
                _ => String::new(),
            };
            serde_json::json!({
                "name": s.name,
                "op": s.op.kind(),
                "detail": detail,
                "outputs": s.outputs.iter().map(|&o| shape(o)).collect::<Vec<_>>(),
            })
        })
        .collect();
    let outputs: Vec<serde_json::Value> = plan
        .outputs
        .iter()
        .map(|(n, id)| serde_json::json!({"name": n, "shape": shape(*id)}))
        .collect();
    // Built models count their parameters by part; the plan's count would include the Detect
    // head's grid constants.
    let parameters = built.as_ref().map_or(st.parameters, |b| b.total_params);
    let parts: serde_json::Map<String, serde_json::Value> = built
        .iter()
        .flat_map(|b| b.parts.iter())
        .map(|(k, v)| (k.clone(), (*v).into()))
        .collect();
    if args.json {
        return print_json(&serde_json::json!({
            "model": model_name,
            "backbone_parameters": built.as_ref().map(|b| b.backbone_params),
            "parameters_by_part": parts,
            "producer": st.producer,
            "opset": st.opset,
            "input": {"name": plan.input_name, "shape": plan.input_shape()},
            "outputs": outputs,
            "parameters": parameters,
            "onnx_nodes": st.onnx_nodes,
            "folded_nodes": st.folded_nodes,
            "fused_activations": st.fused_activations,
            "steps": plan.steps.len(),
            "buffers": plan.buffer_lens.len(),
            "activation_mib": plan.activation_floats() as f64 * 4.0 / (1 << 20) as f64,
            "layers": layers,
        }));
    }
    println!("{model_name} ({}, opset {})", st.producer, st.opset);
    if let Some(b) = &built {
        let by_part: Vec<String> = b.parts.iter().map(|(k, v)| format!("{k} {v}")).collect();
        println!(
            "parameters: {} total, {} backbone ({})",
            b.total_params,
            b.backbone_params,
            by_part.join(", ")
        );
    }
    println!("input  {} {:?}", plan.input_name, plan.input_shape());
    for (n, id) in &plan.outputs {
        println!("output {n} {:?}", shape(*id));
    }
    println!(
        "{} parameters; {} ONNX nodes -> {} steps ({} folded to constants, {} activations fused); \
         {} buffers, {:.1} MiB of activations",
        parameters,
        st.onnx_nodes,
        plan.steps.len(),
        st.folded_nodes,
        st.fused_activations,
        plan.buffer_lens.len(),
        plan.activation_floats() as f64 * 4.0 / (1 << 20) as f64
    );
    for (i, l) in layers.iter().enumerate() {
        println!(
            "{i:>4} {:<12} {:<24} {:<36} {}",
            l["op"].as_str().unwrap_or(""),
            l["detail"].as_str().unwrap_or(""),
            l["name"].as_str().unwrap_or(""),
            l["outputs"]
        );
    }
    Ok(())
}
