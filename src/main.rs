//! The `rpeod` command line. Each subcommand lives in `cli/<name>.rs` and only parses, calls the
//! library and prints; errors get their context here and exit with code 2.

mod cli;

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "rpeod",
    version,
    about = "Real-time pose estimation and object detection for aerial robots",
    long_about = "Real-time pose estimation and object detection for aerial robots.\n\n\
                  Run without a subcommand for the built-in demo."
)]
struct Cli {
    /// Configuration file (TOML); built-in defaults when absent.
    #[arg(long, global = true, value_name = "FILE")]
    config: Option<PathBuf>,
    /// More log output (-v debug, -vv trace); overrides [log] level.
    #[arg(short, long, global = true, action = clap::ArgAction::Count)]
    verbose: u8,
    /// Only errors on stderr.
    #[arg(short, long, global = true)]
    quiet: bool,
    /// Kalibr `camchain-imucam.yaml`: replaces the sequence's camera calibrations and sets the
    /// camera-IMU time offset from `timeshift_cam_imu`.
    #[arg(long, global = true, value_name = "FILE")]
    camchain: Option<PathBuf>,
    /// Kalibr `imu.yaml`: replaces the sequence's IMU noise model.
    #[arg(long = "imu-yaml", global = true, value_name = "FILE")]
    imu_yaml: Option<PathBuf>,
    #[command(subcommand)]
    command: Option<Command>,
}

#[derive(Subcommand)]
enum Command {
    /// The built-in demo (what `rpeod` with no arguments runs).
    Demo(cli::demo::Args),
    /// Summarise an EuRoC ASL sequence: streams, rates, calibration.
    Info(cli::info::Args),
    /// Evaluate an estimated trajectory against ground truth (ATE, rotation error, RPE).
    Eval(cli::eval::Args),
    /// Write a synthetic EuRoC sequence: rendered stereo images, IMU and ground truth.
    Simulate(cli::simulate::Args),
    /// Render a YOLO training set of the simulator's target (images, labels, data.yaml).
    Dataset(cli::dataset::Args),
    /// Visual-inertial odometry on an EuRoC sequence (or a folder of them): trajectory, ATE, timing.
    Euroc(cli::euroc::Args),
    /// Run the visual front end alone on a sequence (features, tracks, timing).
    Track(cli::track::Args),
    /// Detect objects in images with a YOLOv5 ONNX model (CPU, or GPU with --backend gpu).
    Detect(cli::detect::Args),
    /// The onboard service: replay/sensors -> front end -> estimator -> MAVLink to PX4 (+ follow).
    Run(cli::run::Args),
    /// Live cameras -> an EuRoC ASL folder (replay, benchmarks, Kalibr calibration).
    Record(cli::record::Args),
    /// List V4L2 cameras with their formats, sizes and rates (what a camera URL needs).
    Devices(cli::devices::Args),
    /// Time the detector's inference (median and p95 latency).
    DetectBench(cli::detect::BenchArgs),
    /// What the planner makes of an ONNX model: layers, output shapes, parameter count.
    ModelInfo(cli::detect::InfoArgs),
}

fn main() -> ExitCode {
    // Like other Unix tools, stop quietly when the reader of our output goes away
    // (`rpeod track ... | head`) instead of panicking on a failed print.
    #[cfg(unix)]
    // SAFETY: restoring the default disposition of SIGPIPE before any thread starts.
    unsafe {
        use nix::sys::signal::{SigHandler, Signal, signal};
        let _ = signal(Signal::SIGPIPE, SigHandler::SigDfl);
    }
    let args = Cli::parse();
    let result = cli::Context::new(args.config.as_deref(), args.verbose, args.quiet)
        .and_then(|ctx| ctx.with_calibration(args.camchain.as_deref(), args.imu_yaml.as_deref()))
        .and_then(|ctx| {
            match args
                .command
                .unwrap_or(Command::Demo(cli::demo::Args::default()))
            {
                Command::Demo(a) => cli::demo::run(&ctx, a),
                Command::Info(a) => cli::info::run(&ctx, a),
                Command::Eval(a) => cli::eval::run(&ctx, a),
                Command::Simulate(a) => cli::simulate::run(&ctx, a),
                Command::Dataset(a) => cli::dataset::run(&ctx, a),
                Command::Track(a) => cli::track::run(&ctx, a),
                Command::Euroc(a) => cli::euroc::run(&ctx, a),
                Command::Detect(a) => cli::detect::run(&ctx, a),
                Command::Run(a) => cli::run::run(&ctx, a),
                Command::Record(a) => cli::record::run(&ctx, a),
                Command::Devices(a) => cli::devices::run(&ctx, a),
                Command::DetectBench(a) => cli::detect::bench(&ctx, a),
                Command::ModelInfo(a) => cli::detect::info(&ctx, a),
            }
        });
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            for cause in e.chain().skip(1) {
                eprintln!("  caused by: {cause}");
            }
            ExitCode::from(2)
        }
    }
}
