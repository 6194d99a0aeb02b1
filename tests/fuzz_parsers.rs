//! Seeded mutation fuzzing of every parser of outside input: ONNX models, sensor.yaml, EuRoC
//! CSVs and folders, TUM trajectories, config TOML, PNG images and MAVLink frames.
//!
//! Each parser starts from real valid inputs (the shared EuRoC files, the shared YOLOv5n, the
//! shipped config.toml; generated ones where the shared data is absent) and gets a fixed number
//! of mutated copies: bit flips, truncation, byte insertion and deletion, duplicated or swapped
//! lines and fields, numbers replaced by huge values, NaN or infinity, YAML/TOML/CSV syntax
//! characters. Every case runs on its own thread under `catch_unwind` with a time budget, and
//! must end without a panic, within the budget, and, when it is refused, with an error that
//! names its input (the file path, or the source name given to the parser).
//!
//! The mutations are a pure function of the seed (`RPEOD_FUZZ_SEED`, default below), so a
//! failure names the seed, parser, case and mutations that reproduce it; `RPEOD_FUZZ_SCALE`
//! multiplies the case counts for a longer local run.

mod common;
#[path = "common/fuzz.rs"]
mod fuzz;

use fuzz::*;

use std::path::Path;
use std::sync::Arc;
use std::time::{Duration, Instant};

use rand::Rng;
use rand_chacha::ChaCha8Rng;

#[test]
fn config_toml() {
    let base = include_bytes!("../config.toml").to_vec();
    let check: Arc<Check> = Arc::new(|_base, data, _dir| {
        let text = String::from_utf8_lossy(&data);
        match rpeod::config::Config::parse(Path::new("fuzz/config.toml"), &text) {
            Ok(_) => Ok(Outcome::Accepted),
            Err(e) => named(e.to_string(), "fuzz/config.toml"),
        }
    });
    fuzz(
        "config.toml",
        &[("config.toml".into(), base)],
        600,
        true,
        check,
    );
}

#[test]
fn sensor_yaml() {
    use rpeod::dataset::sensor_yaml::SensorYaml;
    let tmp = tempfile::tempdir().unwrap();
    let fixture = fixture_seq(tmp.path());
    let mut bases = Vec::new();
    let mut roots = vec![fixture.join("mav0")];
    roots.extend(euroc_micro().map(|p| p.join("mav0")));
    for root in roots {
        for s in ["cam0", "cam1", "imu0"] {
            let p = root.join(s).join("sensor.yaml");
            bases.push((p.display().to_string(), std::fs::read(&p).unwrap()));
        }
    }
    let check: Arc<Check> = Arc::new(|_base, data, dir| {
        let path = write(dir, "sensor.yaml", &data);
        let name = path.display().to_string();
        let y = match SensorYaml::read(&path) {
            Ok(y) => y,
            Err(e) => return named(e.to_string(), &name),
        };
        // A file may hold a camera or an IMU: either reading is fine, both refusing must name it.
        let cam = y.camera().map_err(|e| e.to_string());
        let imu = y.imu().map_err(|e| e.to_string());
        match (cam, imu) {
            (Ok(_), _) | (_, Ok(_)) => Ok(Outcome::Accepted),
            (Err(a), Err(b)) => named(a, &name).and(named(b, &name)),
        }
    });
    fuzz("sensor.yaml", &bases, 600, true, check);
}

/// The EuRoC reader over a whole folder: one file of a sequence mutated per case.
#[test]
fn euroc_folder() {
    use rpeod::dataset::{EurocSequence, ReadOptions};
    let tmp = tempfile::tempdir().unwrap();
    let mut seqs = vec![fixture_seq(tmp.path())];
    if let Some(micro) = euroc_micro() {
        // The real files (IMU and ground truth shortened), the real frames linked in.
        let seq = tmp.path().join("V1_01_micro");
        for (rel, lines) in [
            ("cam0/data.csv", usize::MAX),
            ("cam1/data.csv", usize::MAX),
            ("cam0/sensor.yaml", usize::MAX),
            ("cam1/sensor.yaml", usize::MAX),
            ("imu0/data.csv", 600),
            ("imu0/sensor.yaml", usize::MAX),
            ("state_groundtruth_estimate0/data.csv", 300),
            ("state_groundtruth_estimate0/sensor.yaml", usize::MAX),
            ("body.yaml", usize::MAX),
        ] {
            let dst = seq.join("mav0").join(rel);
            std::fs::create_dir_all(dst.parent().unwrap()).unwrap();
            std::fs::write(&dst, head(&micro.join("mav0").join(rel), lines)).unwrap();
        }
        for cam in ["cam0", "cam1"] {
            std::os::unix::fs::symlink(
                micro.join("mav0").join(cam).join("data"),
                seq.join("mav0").join(cam).join("data"),
            )
            .unwrap();
        }
        seqs.push(seq);
    }
    let files = [
        "cam0/data.csv",
        "cam1/data.csv",
        "cam0/sensor.yaml",
        "imu0/data.csv",
        "imu0/sensor.yaml",
        "state_groundtruth_estimate0/data.csv",
    ];
    for seq in seqs {
        let mut bases = Vec::new();
        for f in files {
            let p = seq.join("mav0").join(f);
            if p.is_file() {
                bases.push((f.to_string(), std::fs::read(&p).unwrap()));
            }
        }
        // Each case rewrites the file its base came from and restores it afterwards.
        let seq = Arc::new(seq);
        let originals = Arc::new(bases.clone());
        let (s2, o2) = (seq.clone(), originals.clone());
        let check: Arc<Check> = Arc::new(move |b, data, _dir| {
            let (rel, original) = &o2[b];
            let file = s2.join("mav0").join(rel);
            std::fs::write(&file, &data).unwrap();
            let r = EurocSequence::open(&s2, &ReadOptions::default());
            std::fs::write(&file, original).unwrap();
            match r {
                Ok(_) => Ok(Outcome::Accepted),
                Err(e) => named(e.to_string(), &file.display().to_string()),
            }
        });
        let label = format!(
            "EuRoC folder {}",
            seq.file_name().unwrap().to_string_lossy()
        );
        fuzz(&label, &bases, 150 * bases.len(), true, check);
    }
}

/// Trajectory files: TUM (`read_tum`, `read_trajectory`) and EuRoC ground-truth CSV.
#[test]
fn trajectories() {
    use rpeod::dataset::trajectory::{read_euroc_groundtruth, read_trajectory};
    let tmp = tempfile::tempdir().unwrap();
    let fixture = fixture_seq(tmp.path());
    let gt = fixture.join("mav0/state_groundtruth_estimate0/data.csv");
    let mut bases = vec![(
        "fixture ground truth".to_string(),
        std::fs::read(&gt).unwrap(),
    )];
    if let Some(p) = common::shared("data/imu/V1_01_full/groundtruth.tum") {
        bases.push(("V1_01 groundtruth.tum".into(), head(&p, 300)));
    }
    if let Some(p) = common::shared("data/eval/V1_02_rpg/stamped_traj_estimate.txt") {
        bases.push(("V1_02 estimate".into(), head(&p, 300)));
    }
    if let Some(p) = euroc_micro() {
        let gt = p.join("mav0/state_groundtruth_estimate0/data.csv");
        bases.push(("V1_01 ground-truth CSV".into(), head(&gt, 300)));
    }
    let check: Arc<Check> = Arc::new(|_base, data, dir| {
        let path = write(dir, "trajectory.txt", &data);
        let name = path.display().to_string();
        let a = read_trajectory(&path)
            .map(|_| ())
            .map_err(|e| e.to_string());
        let b = read_euroc_groundtruth(&path)
            .map(|_| ())
            .map_err(|e| e.to_string());
        for e in [&a, &b].into_iter().filter_map(|r| r.as_ref().err()) {
            named(e.clone(), &name)?;
        }
        Ok(if a.is_ok() {
            Outcome::Accepted
        } else {
            Outcome::Refused
        })
    });
    fuzz("trajectory", &bases, 800, true, check);
}

/// PNG decoding as the EuRoC reader does it (`load_image`, with and without the size check).
#[test]
fn png_images() {
    use rpeod::dataset::euroc::load_image;
    let tmp = tempfile::tempdir().unwrap();
    let fixture = fixture_seq(tmp.path());
    let seq = rpeod::dataset::EurocSequence::open(&fixture, &Default::default()).unwrap();
    let cam = seq.cam0.unwrap();
    let calib = Arc::new(cam.calib.clone());
    let mut bases = vec![(
        "fixture frame".to_string(),
        std::fs::read(&cam.frames[0].path).unwrap(),
    )];
    if let Some(micro) = euroc_micro() {
        let frame = micro.join("mav0/cam0/data/1403715273262142976.png");
        bases.push(("V1_01 cam0 frame".into(), std::fs::read(frame).unwrap()));
    }
    if let Some(img) = common::shared("data/images/coffee.png") {
        bases.push(("coffee.png (colour)".into(), std::fs::read(img).unwrap()));
    }
    let check: Arc<Check> = Arc::new(move |_base, data, dir| {
        let path = write(dir, "frame.png", &data);
        let name = path.display().to_string();
        let plain = load_image(&path, None);
        if let Err(e) = &plain {
            return named(e.to_string(), &name);
        }
        if let Err(e) = load_image(&path, Some(&calib)) {
            named(e.to_string(), &name)?;
        }
        Ok(Outcome::Accepted)
    });
    // Most flips land in compressed data; the chunk CRCs catch them, so also flip with the CRC
    // made right again (`png_fix_crc`) to reach the decoder proper.
    let fixed: Arc<Check> = Arc::new({
        let check = check.clone();
        move |b, data, dir| check(b, png_fix_crc(data), dir)
    });
    fuzz("PNG", &bases, 300, false, check);
    fuzz("PNG (CRCs fixed)", &bases, 300, false, fixed);
}

/// Rewrites every PNG chunk's CRC to match its (possibly mutated) type and data.
fn png_fix_crc(mut v: Vec<u8>) -> Vec<u8> {
    let mut i = 8;
    while i + 12 <= v.len() {
        let len = u32::from_be_bytes(v[i..i + 4].try_into().unwrap()) as usize;
        let Some(end) = (i + 8).checked_add(len).filter(|&e| e + 4 <= v.len()) else {
            break;
        };
        let crc = crc32fast::hash(&v[i + 4..end]);
        v[end..end + 4].copy_from_slice(&crc.to_be_bytes());
        i = end + 4;
    }
    v
}

/// ONNX: decoding, planning and running. Byte mutations exercise the protobuf decoder; the
/// structural ones (below) reach the planner and the kernels with well-formed protobufs.
#[test]
fn onnx_models() {
    use prost::Message;
    use rpeod::detector::arch_spec::ArchSpec;
    use rpeod::detector::graph_builder::Weights;
    let spec = ArchSpec::builtin();
    let small = rpeod::detector::yznet::build(&spec, "yznet", Some(32), &mut Weights::random(3))
        .unwrap()
        .model
        .encode_to_vec();
    let mut bases = vec![("yznet 32x32".to_string(), small)];
    if let Some(p) = common::shared("models/yolov5n/yolov5n.onnx") {
        bases.push(("yolov5n".into(), std::fs::read(p).unwrap()));
    }
    // Base 0 (yznet) is also run; yolov5n is planned at its exported 640x640 but not run (a
    // run there takes a second, and its kernels are the ones yznet runs).
    let bytes: Arc<Check> = Arc::new(|base, data, dir| onnx_case(&data, dir, base == 0));
    fuzz("ONNX bytes", &bases, 200, false, bytes);
    let structural: Arc<Check> = Arc::new(|base, data, dir| onnx_case(&data, dir, base == 0));
    let mut rng = rng_for("ONNX structure");
    let mut models = Vec::new();
    for (b, (name, data)) in bases.iter().enumerate() {
        let model = rpeod::detector::onnx::decode_model(data, name).unwrap();
        for k in 0..cases(if name == "yolov5n" { 30 } else { 240 }) {
            let mut m = model.clone();
            let what = mutate_model(&mut rng, &mut m);
            models.push((format!("{name} #{k}: {what}"), b, m.encode_to_vec()));
        }
    }
    // Already mutated: run each once (`fuzz` would mutate the bytes again).
    let mut failures = Vec::new();
    let scratch = tempfile::tempdir().unwrap();
    for (what, b, data) in models {
        if let Err(e) = run_case("onnx", &structural, b, data, scratch.path()) {
            failures.push(format!("{what}: {e}"));
        }
    }
    assert!(
        failures.is_empty(),
        "ONNX structure (RPEOD_FUZZ_SEED={:#x}):\n{}",
        seed(),
        failures.join("\n")
    );
}

/// Loads and plans a model file: with `run` as an engine that runs once, else as `rpeod detect`
/// does (a YOLOv5 head checked, not run).
fn onnx_case(data: &[u8], dir: &Path, run: bool) -> Result<Outcome, String> {
    use rpeod::detector::{Detector, DetectorOptions, Engine, PlanOptions};
    let path = write(dir, "model.onnx", data);
    let name = path.display().to_string();
    if !run {
        let opts = DetectorOptions {
            threads: 1,
            ..Default::default()
        };
        return match Detector::from_file(&path, opts) {
            Ok(_) => Ok(Outcome::Accepted),
            Err(e) => named(e.to_string(), &name),
        };
    }
    match Engine::from_file(&path, &PlanOptions::default(), 1) {
        Ok(mut engine) => {
            // A mutated size may plan to gigabytes of activations (refused only past
            // `engine::MAX_FLOATS`): running that would only measure the machine.
            let floats: usize = engine.plan().buffer_lens.iter().sum();
            if run && floats < 1 << 24 {
                engine.run();
            }
            Ok(Outcome::Accepted)
        }
        Err(e) => named(e.to_string(), &name),
    }
}

/// One structural change to a decoded model: attributes, shapes, data types, wiring.
fn mutate_model(rng: &mut ChaCha8Rng, m: &mut rpeod::detector::onnx::ModelProto) -> String {
    const INTS: &[i64] = &[0, -1, -2, 1, 2, 3, 7, 1 << 20, 1 << 40, i64::MAX, i64::MIN];
    const OPS: &[&str] = &[
        "Conv",
        "Relu",
        "Add",
        "Mul",
        "Concat",
        "Reshape",
        "Transpose",
        "Split",
        "Slice",
        "Resize",
        "MaxPool",
        "Sigmoid",
        "Gemm",
        "Flatten",
        "Shape",
        "Gather",
        "Nope",
        "",
    ];
    let g = m.graph.as_mut().unwrap();
    let nn = g.node.len();
    let pick = |rng: &mut ChaCha8Rng, v: &[i64]| v[rng.random_range(0..v.len())];
    match rng.random_range(0..10) {
        0 => {
            let k = rng.random_range(0..nn);
            let node = &mut g.node[k];
            if node.attribute.is_empty() {
                return format!("node {k}: no attributes to change");
            }
            let a = rng.random_range(0..node.attribute.len());
            let attr = &mut node.attribute[a];
            let x = pick(rng, INTS);
            if !attr.ints.is_empty() {
                let i = rng.random_range(0..attr.ints.len());
                attr.ints[i] = x;
            } else {
                attr.i = Some(x);
            }
            if rng.random_bool(0.2) {
                attr.f = Some(f32::NAN);
                attr.floats.push(f32::INFINITY);
            }
            format!("node {k} attribute {:?} -> {x}", attr.name)
        }
        1 => {
            let k = rng.random_range(0..nn);
            let node = &mut g.node[k];
            if !node.attribute.is_empty() {
                let a = rng.random_range(0..node.attribute.len());
                node.attribute.remove(a);
            }
            format!("node {k}: attribute removed")
        }
        2 => {
            let k = rng.random_range(0..nn);
            let op = OPS[rng.random_range(0..OPS.len())];
            g.node[k].op_type = Some(op.into());
            format!("node {k} op -> {op}")
        }
        3 => {
            let k = rng.random_range(0..nn);
            let node = &mut g.node[k];
            match rng.random_range(0..3) {
                0 if !node.input.is_empty() => {
                    node.input.pop();
                }
                1 => node
                    .input
                    .push(node.input.first().cloned().unwrap_or_default()),
                _ => node.input.reverse(),
            }
            format!("node {k} inputs -> {:?}", node.input)
        }
        4 => {
            let (a, b) = (rng.random_range(0..nn), rng.random_range(0..nn));
            g.node.swap(a, b);
            format!("nodes {a} and {b} swapped")
        }
        5 => {
            let k = rng.random_range(0..nn);
            g.node.remove(k);
            format!("node {k} removed")
        }
        6 if !g.initializer.is_empty() => {
            let k = rng.random_range(0..g.initializer.len());
            let t = &mut g.initializer[k];
            let what = match rng.random_range(0..4) {
                0 if !t.dims.is_empty() => {
                    let d = rng.random_range(0..t.dims.len());
                    t.dims[d] = pick(rng, INTS);
                    "a dimension"
                }
                1 => {
                    t.dims.push(pick(rng, INTS));
                    "an extra dimension"
                }
                2 => {
                    t.data_type = Some(rng.random_range(0..20));
                    "the data type"
                }
                _ => {
                    if let Some(r) = t.raw_data.as_mut() {
                        r.truncate(r.len() / 2);
                    }
                    t.float_data.truncate(t.float_data.len() / 2);
                    t.int64_data.truncate(t.int64_data.len() / 2);
                    "half the data"
                }
            };
            format!("initializer {:?}: {what}", t.name)
        }
        7 => {
            let input = g.input.iter_mut().find(|i| {
                !g.initializer
                    .iter()
                    .any(|t| t.name.is_some() && t.name == i.name)
            });
            let Some(input) = input else {
                return "no runtime input".into();
            };
            let dims = input
                .r#type
                .as_mut()
                .and_then(|t| t.tensor_type.as_mut())
                .and_then(|t| t.shape.as_mut());
            let x = pick(rng, INTS);
            if let Some(s) = dims {
                if !s.dim.is_empty() {
                    let d = rng.random_range(0..s.dim.len());
                    s.dim[d].dim_value = Some(x);
                }
            }
            format!("image input dimension -> {x}")
        }
        8 => {
            if let Some(o) = g.output.first_mut() {
                o.name = Some("nowhere".into());
            }
            "output renamed".into()
        }
        _ => {
            let v = pick(rng, INTS);
            if let Some(o) = m.opset_import.first_mut() {
                o.version = Some(v);
            }
            format!("opset -> {v}")
        }
    }
}

// ---------------------------------------------------------------------------------------------
// MAVLink
// ---------------------------------------------------------------------------------------------

/// What the service's receive thread does with each parsed message (service/pipeline.rs
/// `link_rx`): TIMESYNC classified and its answers filtered, HIGHRES_IMU ingested with the
/// current offset, COMMAND_ACKs given to the interval requester.
struct Rx {
    timesync: rpeod::link::timesync::TimeSync,
    imu: rpeod::link::highres_imu::HighresImuIngest,
    interval: rpeod::link::message_interval::IntervalRequester,
    now_ns: i64,
}

impl Rx {
    fn new() -> Self {
        let mut timesync = rpeod::link::timesync::TimeSync::new();
        for k in 0..8 {
            timesync.sent(1_000_000_000 + k * 200_000_000);
        }
        Rx {
            timesync,
            imu: Default::default(),
            interval: rpeod::link::message_interval::IntervalRequester::new(105, 200.0, 1.0),
            now_ns: 2_000_000_000,
        }
    }

    fn take(&mut self, m: &mavlink::dialects::common::MavMessage) {
        use mavlink::dialects::common::MavMessage;
        use rpeod::link::timesync::{TimesyncKind, classify};
        self.now_ns += 1_000_000;
        let _ = rpeod::link::messages::name(m);
        match m {
            MavMessage::TIMESYNC(t) => {
                if let TimesyncKind::Response { tc1, ts1 } = classify(t.tc1, t.ts1) {
                    self.timesync.response(tc1, ts1, self.now_ns);
                }
                let _ = self.timesync.offset_ns();
            }
            MavMessage::HIGHRES_IMU(d) => {
                let _ = self.imu.take(d, self.timesync.offset_ns(), self.now_ns);
            }
            MavMessage::COMMAND_ACK(a) => {
                self.interval
                    .ack(a.command, a.result, self.now_ns as f64 * 1e-9);
                let _ = self.interval.poll(self.now_ns as f64 * 1e-9);
            }
            _ => {}
        }
    }
}

/// A valid stream of what PX4 sends us: HEARTBEAT, TIMESYNC (requests and answers to ours),
/// HIGHRES_IMU, COMMAND_ACK; `extreme` fills the fields with edge values instead.
fn mavlink_stream(rng: &mut ChaCha8Rng, extreme: bool) -> Vec<u8> {
    use mavlink::dialects::common::*;
    let f = |rng: &mut ChaCha8Rng, ok: f32| -> f32 {
        if extreme {
            [
                f32::NAN,
                f32::INFINITY,
                -f32::INFINITY,
                f32::MAX,
                f32::MIN_POSITIVE,
                0.0,
                ok,
            ][rng.random_range(0..7)]
        } else {
            ok
        }
    };
    let i = |rng: &mut ChaCha8Rng, ok: i64| -> i64 {
        if extreme {
            [i64::MIN, i64::MAX, -1, 0, 1, ok][rng.random_range(0..6)]
        } else {
            ok
        }
    };
    let mut out = Vec::new();
    let header = mavlink::MavHeader {
        system_id: 1,
        component_id: 1,
        sequence: 0,
    };
    for k in 0..12i64 {
        let t_us = (3_000_000 + k * 5_000) as u64;
        let msgs = [
            MavMessage::HEARTBEAT(HEARTBEAT_DATA {
                autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
                ..Default::default()
            }),
            MavMessage::TIMESYNC(TIMESYNC_DATA {
                tc1: i(rng, if k % 2 == 0 { 0 } else { 6_000_000_000 + k }),
                ts1: i(rng, 1_000_000_000 + (k % 8) * 200_000_000),
                ..Default::default()
            }),
            MavMessage::HIGHRES_IMU(HIGHRES_IMU_DATA {
                time_usec: if extreme && rng.random_bool(0.3) {
                    u64::MAX - rng.random_range(0..3)
                } else {
                    t_us
                },
                xacc: f(rng, 0.1),
                yacc: f(rng, -0.2),
                zacc: f(rng, -9.81),
                xgyro: f(rng, 0.01),
                ygyro: f(rng, 0.02),
                zgyro: f(rng, -0.03),
                fields_updated: HighresImuUpdatedFlags::from_bits_truncate(if extreme {
                    rng.random()
                } else {
                    0x1fff
                }),
                ..Default::default()
            }),
            MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
                command: MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
                result: if k % 3 == 0 {
                    MavResult::MAV_RESULT_IN_PROGRESS
                } else {
                    MavResult::MAV_RESULT_TEMPORARILY_REJECTED
                },
                ..Default::default()
            }),
        ];
        for m in &msgs {
            mavlink::write_v2_msg(&mut out, header, m).unwrap();
        }
    }
    out
}

/// Parses a byte stream as the link's UDP reader does and hands each message to [`Rx`].
fn mavlink_case(data: Vec<u8>) -> Result<Outcome, String> {
    use mavlink::dialects::common::MavMessage;
    let mut reader = mavlink::MavlinkReader::new(&data[..]);
    let mut rx = Rx::new();
    let mut parsed = 0;
    // Each read consumes bytes or ends the stream; the bound only guards against a reader that
    // would neither.
    for _ in 0..data.len() + 16 {
        match reader.read_message::<MavMessage>(mavlink::MavlinkVersion::V2) {
            Ok((_, m)) => {
                parsed += 1;
                rx.take(&m);
            }
            Err(mavlink::error::MessageReadError::Io(e))
                if e.kind() == std::io::ErrorKind::UnexpectedEof =>
            {
                break;
            }
            Err(_) => {}
        }
    }
    let s = rx.imu.stats();
    assert_eq!(
        s.received,
        s.used + s.skipped(),
        "every HIGHRES_IMU is counted once"
    );
    Ok(if parsed > 0 {
        Outcome::Accepted
    } else {
        Outcome::Refused
    })
}

#[test]
fn mavlink_frames() {
    let mut rng = rng_for("MAVLink streams");
    let bases = vec![
        ("valid stream".to_string(), mavlink_stream(&mut rng, false)),
        (
            "edge-value fields".to_string(),
            mavlink_stream(&mut rng, true),
        ),
        (
            "edge-value fields 2".to_string(),
            mavlink_stream(&mut rng, true),
        ),
    ];
    let check: Arc<Check> = Arc::new(|_base, data, _dir| mavlink_case(data));
    fuzz("MAVLink", &bases, 1500, false, check);
}

/// The real receive path: mutated datagrams into a `udpin` [`rpeod::link::Link`] listening to
/// autopilot (1, 42), then a valid HEARTBEAT from it that must still come through.
#[test]
fn mavlink_link_survives_mutated_datagrams() {
    use mavlink::dialects::common::{HEARTBEAT_DATA, MavAutopilot, MavMessage, MavType};
    use rpeod::link::connection::LinkCounters;
    use rpeod::link::{Link, LinkOptions};
    let port = std::net::UdpSocket::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let o = LinkOptions {
        system_id: 1,
        component_id: 197,
        // A component id the mutated stream does not use, so only this HEARTBEAT counts.
        autopilot: Some((1, 42)),
        signing: None,
    };
    let server = Link::open_with(&format!("udpin:127.0.0.1:{port}"), &o).unwrap();
    let raw = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    let mut rng = rng_for("MAVLink datagrams");
    let base = mavlink_stream(&mut rng, true);
    let sent = cases(200);
    for _ in 0..sent {
        let (d, _) = mutate(&mut rng, &base[..base.len().min(1400)], false);
        if !d.is_empty() {
            raw.send_to(&d[..d.len().min(1400)], ("127.0.0.1", port))
                .unwrap();
        }
    }
    let client = Link::open(&format!("udpout:127.0.0.1:{port}"), 1, 42).unwrap();
    let px4 = MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        mavtype: MavType::MAV_TYPE_QUADROTOR,
        autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
        ..HEARTBEAT_DATA::default()
    });
    let mut counters = LinkCounters::default();
    let started = Instant::now();
    let mut heard = false;
    while !heard && started.elapsed() < Duration::from_secs(20) {
        client.send(&px4).unwrap();
        while let Some((h, m)) = server.recv(&mut counters) {
            let heartbeat = matches!(m, MavMessage::HEARTBEAT(_));
            heard |= heartbeat && (h.system_id, h.component_id) == (1, 42);
        }
    }
    eprintln!("link: {sent} mutated datagrams, counted {counters:?}");
    assert!(
        heard,
        "the HEARTBEAT after the mutated datagrams never came through"
    );
    assert!(
        counters.garbage_bytes > 0,
        "mutated datagrams must count as garbage: {counters:?}"
    );
}
