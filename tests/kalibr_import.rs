//! Kalibr calibration import against the shared EuRoC files: the camchain and imu.yaml that
//! Kalibr's own layout gives must reproduce the V1_01 folder's sensor.yaml files.

mod common;

use rpeod::calib::isometry_to_row_major;
use rpeod::dataset::kalibr::{KalibrCamchain, read_imu_yaml};
use rpeod::dataset::sensor_yaml::SensorYaml;

#[test]
fn euroc_camchain_reproduces_the_v1_01_sensor_yaml() {
    let (Some(chain), Some(imu_yaml), Some(seq)) = (
        common::shared("data/calib/euroc-camchain-imucam.yaml"),
        common::shared("data/calib/euroc-imu.yaml"),
        common::shared("data/euroc/V1_01_micro/mav0"),
    ) else {
        return;
    };
    let chain = KalibrCamchain::read(&chain).unwrap();
    // The EuRoC camchain's T_cn_cnm1 is consistent with its T_cam_imu pair.
    assert!(chain.warnings.is_empty(), "{:?}", chain.warnings);
    assert_eq!(chain.cameras.len(), 2);
    assert_eq!(chain.time_offset_s(), 0.0);
    for (i, cam) in chain.cameras.iter().enumerate() {
        let yaml = SensorYaml::read(&seq.join(format!("cam{i}/sensor.yaml"))).unwrap();
        let want = yaml.camera().unwrap();
        let got = cam.calibration(want.rate_hz);
        assert_eq!((got.width, got.height), (want.width, want.height));
        assert_eq!(got.intrinsics, want.intrinsics, "cam{i} intrinsics");
        assert_eq!(got.distortion, want.distortion, "cam{i} distortion");
        let (g, w) = (
            isometry_to_row_major(&got.t_b_s),
            isometry_to_row_major(&want.t_b_s),
        );
        let worst = g
            .iter()
            .zip(&w)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        // sensor.yaml prints 12 significant digits; the camchain 16.
        assert!(worst < 1e-9, "cam{i} T_BS differs by {worst:e}");
    }
    let imu = read_imu_yaml(&imu_yaml).unwrap();
    let want = SensorYaml::read(&seq.join("imu0/sensor.yaml"))
        .unwrap()
        .imu()
        .unwrap();
    assert_eq!(imu.rate_hz, want.rate_hz);
    assert_eq!(imu.gyro_noise_density, want.gyro_noise_density);
    assert_eq!(imu.gyro_random_walk, want.gyro_random_walk);
    assert_eq!(imu.accel_noise_density, want.accel_noise_density);
    assert_eq!(imu.accel_random_walk, want.accel_random_walk);
    assert_eq!(imu.t_b_s, want.t_b_s);
}

#[test]
fn openvins_style_copy_of_the_euroc_camchain_reads_the_same() {
    let Some(path) = common::shared("data/calib/euroc-camchain-imucam.yaml") else {
        return;
    };
    let text = std::fs::read_to_string(&path).unwrap();
    let kalibr = KalibrCamchain::parse(&path, &text).unwrap();
    // OpenVINS keeps `%YAML:1.0` first and comments after values.
    let copy = format!("%YAML:1.0 # need to specify the file type at the top!\n\n{text}").replace(
        "intrinsics: [458.654, 457.296, 367.215, 248.375]",
        "intrinsics: [458.654, 457.296,\n     367.215, 248.375] #fu, fv, cu, cv",
    );
    let copy = KalibrCamchain::parse(std::path::Path::new("copy.yaml"), &copy).unwrap();
    assert_eq!(kalibr.cameras, copy.cameras);
}

#[test]
fn info_with_camchain_and_imu_yaml() {
    let (Some(chain), Some(imu_yaml), Some(seq)) = (
        common::shared("data/calib/euroc-camchain-imucam.yaml"),
        common::shared("data/calib/euroc-imu.yaml"),
        common::shared("data/euroc/V1_01_micro"),
    ) else {
        return;
    };
    let (chain, imu_yaml, seq) = (
        chain.to_str().unwrap(),
        imu_yaml.to_str().unwrap(),
        seq.to_str().unwrap(),
    );
    let plain = common::json(&common::rpeod(&["info", seq, "--json"]));
    let o = common::rpeod(&[
        "info",
        seq,
        "--json",
        "--camchain",
        chain,
        "--imu-yaml",
        imu_yaml,
    ]);
    let imported = common::json(&o);
    let (p, i) = (&plain["calibration"], &imported["calibration"]);
    for cam in ["cam0", "cam1"] {
        assert_eq!(p[cam]["intrinsics"], i[cam]["intrinsics"], "{cam}");
        assert_eq!(
            p[cam]["rate_hz"], i[cam]["rate_hz"],
            "{cam} keeps its frame rate"
        );
        let (a, b) = (
            p[cam]["t_b_s"].as_array().unwrap(),
            i[cam]["t_b_s"].as_array().unwrap(),
        );
        for (x, y) in a.iter().zip(b) {
            assert!(
                (x.as_f64().unwrap() - y.as_f64().unwrap()).abs() < 1e-9,
                "{cam}"
            );
        }
    }
    assert_eq!(p["imu"], i["imu"]);

    // A camchain for another camera size is refused with both sizes named.
    let dir = tempfile::tempdir().unwrap();
    let small = dir.path().join("camchain.yaml");
    std::fs::write(
        &small,
        std::fs::read_to_string(chain)
            .unwrap()
            .replace("[752, 480]", "[640, 480]"),
    )
    .unwrap();
    let o = common::rpeod(&["info", seq, "--camchain", small.to_str().unwrap()]);
    common::assert_clean_failure(
        &o,
        &["camchain.yaml", "cam0.resolution", "640x480", "752x480"],
    );
    // A missing file is named.
    let o = common::rpeod(&["info", seq, "--imu-yaml", "/nonexistent/imu.yaml"]);
    common::assert_clean_failure(&o, &["/nonexistent/imu.yaml"]);
}

#[test]
fn calibration_section_of_the_config() {
    let (Some(chain), Some(seq)) = (
        common::shared("data/calib/euroc-camchain-imucam.yaml"),
        common::shared("data/euroc/V1_01_micro"),
    ) else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    // The same camchain with a 5 ms time shift and an edited intrinsic, named by the config.
    let edited = dir.path().join("camchain.yaml");
    let text = std::fs::read_to_string(&chain)
        .unwrap()
        .replace("timeshift_cam_imu: 0.0", "timeshift_cam_imu: 0.005")
        .replace("458.654", "460.0");
    std::fs::write(&edited, text).unwrap();
    let cfg = dir.path().join("config.toml");
    std::fs::write(
        &cfg,
        format!("[calibration]\ncamchain = {:?}\n", edited.to_str().unwrap()),
    )
    .unwrap();
    let o = common::rpeod(&[
        "--config",
        cfg.to_str().unwrap(),
        "info",
        seq.to_str().unwrap(),
        "--json",
    ]);
    let j = common::json(&o);
    assert_eq!(j["calibration"]["cam0"]["intrinsics"]["fx"], 460.0);
    // An unknown key in the section is refused, naming it.
    std::fs::write(&cfg, "[calibration]\ncamchian = \"x\"\n").unwrap();
    let o = common::rpeod(&[
        "--config",
        cfg.to_str().unwrap(),
        "info",
        seq.to_str().unwrap(),
    ]);
    common::assert_clean_failure(&o, &["camchian"]);
}
