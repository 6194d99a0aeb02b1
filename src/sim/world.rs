//! The world around the flight: a room sized for it (the scenario's, or a Vicon-sized room
//! around a recorded path), textured walls, obstacle boxes kept clear of the path, and the
//! walking person the detector should find.

use std::path::Path;

use nalgebra::Vector3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::SimError;
use super::flight::Flight;
use super::motion::Motion;
use super::options::{MotionSource, SimOptions};
use super::scenarios::Room;
use super::scene::{Aabb, Billboard, Material, Scene};
use super::texture::Texture;
use crate::types::TimestampNs;

/// Wall textures: the CC0 photos without people (a person on a wall would be a false target for
/// the detector) plus procedural ones; the astronaut photo, when found, is appended last and used
/// only for the target billboard. Returns the textures, how many are for walls, and the
/// astronaut's index. With `repeated`, the walls get periodic motifs instead (see [`Texture::periodic`]).
fn load_textures(
    photos: Option<&Path>,
    seed: u64,
    repeated: bool,
) -> (Vec<Texture>, usize, Option<usize>) {
    let mut textures = Vec::new();
    let load = |name: &str| -> Option<Texture> {
        let path = photos?.join(name);
        match image::open(&path) {
            Ok(img) => Some(Texture::from_image(&img.to_luma8(), 512)),
            Err(e) => {
                tracing::warn!("texture {}: {e}; skipped", path.display());
                None
            }
        }
    };
    let photo_walls: &[&str] = if repeated {
        &[]
    } else {
        &[
            "chelsea.png",
            "coffee.png",
            "motorcycle_left.png",
            "rocket.jpg",
        ]
    };
    for name in photo_walls.iter().copied() {
        textures.extend(load(name));
    }
    for k in 0..4 {
        let s = seed.wrapping_add(k * 7919);
        textures.push(match repeated {
            // Tiles of 16 and 32 texels: 5-30 px periods at the rooms' viewing distances.
            true => Texture::periodic(s, 512, 16 << (k % 2)),
            false => Texture::procedural(s, 512),
        });
    }
    let walls = textures.len();
    let astronaut = load("astronaut.png").map(|t| {
        textures.push(t);
        walls
    });
    (textures, walls, astronaut)
}

fn random_material(
    rng: &mut ChaCha8Rng,
    n_textures: usize,
    texels_per_m: f64,
    light: f32,
    panel_m: f64,
) -> Material {
    Material {
        texture: rng.random_range(0..n_textures),
        texels_per_m: texels_per_m * rng.random_range(0.7..1.4),
        offset: (rng.random_range(0.0..4096.0), rng.random_range(0.0..4096.0)),
        gain: light * rng.random_range(0.85..1.1),
        bias: rng.random_range(-10.0..10.0),
        panel_m,
        salt: rng.random(),
    }
}

/// Lighting per face (index 2*axis + positive): floors bright, ceilings dim, walls in between,
/// so edges between faces show as they do under real room lights.
const FACE_LIGHT: [f32; 6] = [0.8, 0.7, 0.75, 0.85, 0.9, 0.55];

/// Builds the room around the flight: walls, floor, ceiling and obstacle boxes kept at least
/// `clearance` from every sample of the path (and the target's path).
fn build_scene(
    room: Room,
    bounds: Aabb,
    keep_clear: &[Vector3<f64>],
    photos: Option<&Path>,
    seed: u64,
    repeated: bool,
) -> (Scene, Option<usize>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (textures, n, astronaut) = load_textures(photos, seed, repeated);
    let (wall_density, panel_m, n_boxes, size_range, clearance) = match room {
        Room::Vicon => (300.0, 1.1, 8, (0.4, 1.3), 0.9),
        Room::Hall => (160.0, 2.5, 16, (1.0, 3.5), 1.5),
    };
    // Repeated textures cover whole walls: panel seams would give every view unique corners.
    let panel_m = if repeated { f64::INFINITY } else { panel_m };
    let room_faces =
        std::array::from_fn(|i| random_material(&mut rng, n, wall_density, FACE_LIGHT[i], panel_m));
    let mut boxes = Vec::new();
    let mut attempts = 0;
    while boxes.len() < n_boxes && attempts < 2000 {
        attempts += 1;
        let sx = rng.random_range(size_range.0..size_range.1);
        let sy = rng.random_range(size_range.0..size_range.1);
        let sz = rng.random_range(size_range.0..size_range.1 * 1.6);
        let x = rng.random_range(bounds.min.x + 0.2..bounds.max.x - sx - 0.2);
        let y = rng.random_range(bounds.min.y + 0.2..bounds.max.y - sy - 0.2);
        let b = Aabb {
            min: Vector3::new(x, y, bounds.min.z),
            max: Vector3::new(x + sx, y + sy, bounds.min.z + sz),
        };
        if keep_clear.iter().any(|p| b.contains(p, clearance))
            || boxes
                .iter()
                .any(|(o, _): &(Aabb, _)| o.contains(&b.min, 0.1))
        {
            continue;
        }
        let faces = std::array::from_fn(|i| {
            random_material(
                &mut rng,
                n,
                wall_density * 1.5,
                FACE_LIGHT[i],
                f64::INFINITY,
            )
        });
        boxes.push((b, faces));
    }
    (
        Scene {
            room: bounds,
            room_faces,
            boxes,
            billboard: None,
            spheres: Vec::new(),
            wall_textures: n,
            textures,
        },
        astronaut,
    )
}

/// The target: a person billboard walking an ellipse on the floor at about 0.4 m/s.
pub struct TargetPath {
    centre: Vector3<f64>,
    radii: (f64, f64),
    omega: f64,
}

impl TargetPath {
    /// Centre of the billboard (world) and its velocity at `t`.
    pub fn state(&self, t: f64) -> (Vector3<f64>, Vector3<f64>) {
        let (s, c) = (self.omega * t).sin_cos();
        let p = self.centre + Vector3::new(self.radii.0 * c, self.radii.1 * s, 0.0);
        let v = Vector3::new(
            -self.radii.0 * self.omega * s,
            self.radii.1 * self.omega * c,
            0.0,
        );
        (p, v)
    }
}

/// Billboard size, metres (square, like the photo).
const TARGET_SIZE: f64 = 1.2;

fn path_stats(motion: &dyn Motion, duration: f64) -> (Vec<Vector3<f64>>, f64, f64, Aabb) {
    let mut samples = Vec::new();
    let (mut len, mut vmax) = (0.0, 0.0f64);
    let mut lo = Vector3::repeat(f64::MAX);
    let mut hi = Vector3::repeat(f64::MIN);
    let n = (duration * 20.0).ceil() as usize;
    let mut prev: Option<Vector3<f64>> = None;
    for k in 0..=n {
        let (p, v, _) = motion.translational(duration * k as f64 / n as f64);
        if let Some(q) = prev {
            len += (p - q).norm();
        }
        prev = Some(p);
        vmax = vmax.max(v.norm());
        lo = lo.inf(&p);
        hi = hi.sup(&p);
        samples.push(p);
    }
    (samples, len, vmax, Aabb { min: lo, max: hi })
}

/// The world of one simulation.
pub struct World {
    pub scene: Scene,
    /// The walking target and the texture of its billboard.
    target: Option<(TargetPath, usize)>,
    /// Length of the flown path, m.
    pub path_length_m: f64,
    /// Highest speed along it, m/s.
    pub max_speed_mps: f64,
}

impl World {
    /// Builds the room for `flight`: refuses a flight that leaves it, and a target without its
    /// photo. Each room kind draws its own world from the seed.
    pub fn build(flight: &Flight, opts: &SimOptions) -> Result<Self, SimError> {
        let (room, duration) = (flight.room, flight.duration);
        let (mut keep, path_len, vmax, path_box) = path_stats(flight.motion.as_ref(), duration);
        let bounds = room_bounds(&opts.motion, room, &path_box);
        if !(0..3).all(|i| path_box.min[i] > bounds.min[i] && path_box.max[i] < bounds.max[i]) {
            return Err(SimError::Invalid(format!(
                "the flight leaves the {room:?} room"
            )));
        }
        let target = opts.target.then(|| {
            let c = Vector3::new(
                0.5 * (bounds.min.x + bounds.max.x),
                0.5 * (bounds.min.y + bounds.max.y),
                bounds.min.z + 0.5 * TARGET_SIZE,
            );
            let r = 0.3 * (bounds.max.x - bounds.min.x).min(bounds.max.y - bounds.min.y);
            TargetPath {
                centre: c,
                radii: (r, 0.7 * r),
                omega: 0.4 / r,
            }
        });
        if let Some(tp) = &target {
            for k in 0..200 {
                keep.push(tp.state(duration * k as f64 / 200.0).0);
            }
        }
        let world_seed = opts.seed ^ if room == Room::Hall { 0x4a11 } else { 0x51c0 };
        let (scene, astronaut) = build_scene(
            room,
            bounds,
            &keep,
            opts.photos.as_deref(),
            world_seed,
            opts.faults.repeated_texture,
        );
        let target = match (target, astronaut) {
            (Some(_), None) => {
                return Err(SimError::Invalid(
                    "--target needs the photo data/images/astronaut.png from the shared data (set RPEOD_SHARED)".into(),
                ));
            }
            (Some(tp), Some(tex)) => Some((tp, tex)),
            (None, _) => None,
        };
        Ok(World {
            scene,
            target,
            path_length_m: path_len,
            max_speed_mps: vmax,
        })
    }

    /// Moves the target's billboard to where it is at `t_ns`, turned about the vertical to face
    /// the camera flying `flight`; returns the target's position and velocity (None without a
    /// target).
    pub fn place_target(
        &mut self,
        flight: &Flight,
        t_ns: TimestampNs,
    ) -> Option<(Vector3<f64>, Vector3<f64>)> {
        let (tp, texture) = self.target.as_ref()?;
        let (p, v) = tp.state((t_ns - flight.t0_ns) as f64 * 1e-9);
        let camera = flight.state_at(t_ns).pose.translation.vector;
        let mut n = camera - p;
        n.z = 0.0;
        let normal = if n.norm() > 1e-6 {
            n.normalize()
        } else {
            Vector3::x()
        };
        self.scene.billboard = Some(Billboard {
            base: p - Vector3::new(0.0, 0.0, 0.5 * TARGET_SIZE),
            width: TARGET_SIZE,
            height: TARGET_SIZE,
            normal,
            texture: *texture,
        });
        Some((p, v))
    }
}

/// The room: the scenario's, or a Vicon-sized one (at least 8 x 8 x 4 m) around a recorded path.
fn room_bounds(motion: &MotionSource, room: Room, path_box: &Aabb) -> Aabb {
    match (motion, room) {
        (MotionSource::Scenario(_), Room::Vicon) => Aabb {
            min: Vector3::new(-4.0, -4.0, 0.0),
            max: Vector3::new(4.0, 4.0, 4.0),
        },
        (MotionSource::Scenario(_), Room::Hall) => Aabb {
            min: Vector3::new(-10.0, -10.0, 0.0),
            max: Vector3::new(10.0, 10.0, 10.0),
        },
        (MotionSource::Trajectory(_), _) => {
            let c = 0.5 * (path_box.min + path_box.max);
            let half_x = (0.5 * (path_box.max.x - path_box.min.x) + 2.0).max(4.0);
            let half_y = (0.5 * (path_box.max.y - path_box.min.y) + 2.0).max(4.0);
            Aabb {
                min: Vector3::new(c.x - half_x, c.y - half_y, (path_box.min.z - 0.8).min(0.0)),
                max: Vector3::new(c.x + half_x, c.y + half_y, (path_box.max.z + 1.5).max(4.0)),
            }
        }
    }
}
