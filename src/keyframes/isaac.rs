//! NVIDIA Isaac Sim Replicator (BasicWriter) output, as the seed paper's pipeline writes it,
//! read into the same [`Dataset`] form as format v1.
//!
//! Per frame `NNNN`: `rgb_NNNN.png` (RGBA), `distance_to_image_plane_NNNN.npy` (float32 planar
//! depth in scene units) and `camera_params_NNNN.json` with `cameraViewTransform` and
//! `cameraProjection` (16 numbers each, stored for row vectors as USD does),
//! `renderProductResolution` `[W, H]` and `metersPerSceneUnit`. USD cameras look down -Z with +Y
//! up; [`world_from_camera_from_replicator`] is the one function that turns that into our pose.

use std::path::Path;

use nalgebra::{Isometry3, Matrix3, Matrix4, Rotation3, Translation3, UnitQuaternion};
use serde::Deserialize;

use super::dataset::{
    CameraSpec, Dataset, DatasetError, DepthEncoding, DepthFile, Frame, Manifest, Role,
};
use crate::geometry::{Intrinsics, WorldFromCamera, opencv_from_gl_camera};

/// `camera_params_NNNN.json`, the fields we use.
#[derive(Debug, Clone, Deserialize)]
#[serde(rename_all = "camelCase")]
pub struct ReplicatorCameraParams {
    pub camera_view_transform: Vec<f64>,
    pub camera_projection: Vec<f64>,
    pub render_product_resolution: [u32; 2],
    #[serde(default = "one")]
    pub meters_per_scene_unit: f64,
}

fn one() -> f64 {
    1.0
}

/// Does `dir` look like BasicWriter output?
pub fn looks_like_replicator(dir: &Path) -> bool {
    frame_ids(dir).is_ok_and(|ids| !ids.is_empty())
}

fn frame_ids(dir: &Path) -> std::io::Result<Vec<String>> {
    let mut ids: Vec<String> = std::fs::read_dir(dir)?
        .filter_map(|e| e.ok())
        .filter_map(|e| {
            let name = e.file_name().to_string_lossy().into_owned();
            let id = name
                .strip_prefix("camera_params_")?
                .strip_suffix(".json")?
                .to_string();
            id.bytes().all(|b| b.is_ascii_digit()).then_some(id)
        })
        .collect();
    ids.sort();
    Ok(ids)
}

/// The pose (OpenCV axes, metres) and intrinsics of a Replicator camera.
///
/// `cameraViewTransform` holds the world-to-camera matrix of the USD camera for row vectors
/// (`p_cam = p_world * V`), so `V^T` is the usual column-vector `camera_from_world`. Its inverse
/// is the USD camera's pose, whose translation is scaled to metres and whose axes are turned to
/// OpenCV's by [`opencv_from_gl_camera`]. The projection (also transposed) gives
/// `fx = P[0][0] * W / 2`, `fy = P[1][1] * H / 2`; the principal point is the image centre.
pub fn world_from_camera_from_replicator(
    params: &ReplicatorCameraParams,
) -> Result<(WorldFromCamera, Intrinsics), String> {
    if params.camera_view_transform.len() != 16 || params.camera_projection.len() != 16 {
        return Err("cameraViewTransform and cameraProjection need 16 numbers each".into());
    }
    if !params
        .camera_view_transform
        .iter()
        .chain(&params.camera_projection)
        .all(|v| v.is_finite())
    {
        return Err("camera matrices hold non-finite numbers".into());
    }
    let view = Matrix4::from_row_slice(&params.camera_view_transform).transpose();
    let rotation: Matrix3<f64> = view.fixed_view::<3, 3>(0, 0).into_owned();
    let det = rotation.determinant();
    if (det - 1.0).abs() > 1e-3
        || (rotation.transpose() * rotation - Matrix3::identity())
            .abs()
            .max()
            > 1e-3
    {
        return Err(format!(
            "cameraViewTransform's rotation is not orthonormal (det {det:.6})"
        ));
    }
    let camera_from_world_gl = Isometry3::from_parts(
        Translation3::from(view.fixed_view::<3, 1>(0, 3).into_owned()),
        UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix(&rotation)),
    );
    let mut world_from_gl_camera = camera_from_world_gl.inverse();
    world_from_gl_camera.translation.vector *= params.meters_per_scene_unit;
    let projection = Matrix4::from_row_slice(&params.camera_projection).transpose();
    let [width, height] = params.render_product_resolution;
    let intrinsics = Intrinsics {
        fx: projection[(0, 0)] * width as f64 / 2.0,
        fy: projection[(1, 1)] * height as f64 / 2.0,
        cx: width as f64 / 2.0 - 0.5,
        cy: height as f64 / 2.0 - 0.5,
    };
    Ok((opencv_from_gl_camera(&world_from_gl_camera), intrinsics))
}

/// Reads BasicWriter output into a validated [`Dataset`] (role `keyframes`; depth from
/// `distance_to_image_plane`).
pub fn open_replicator(root: &Path) -> Result<Dataset, DatasetError> {
    let ids = frame_ids(root)
        .map_err(|e| DatasetError::new("dataset_unreadable", None, e.to_string()))?;
    let mut frames = Vec::new();
    let mut camera: Option<CameraSpec> = None;
    for id in ids {
        let params_name = format!("camera_params_{id}.json");
        let bytes = std::fs::read(root.join(&params_name)).map_err(|e| {
            DatasetError::new("file_missing", Some(params_name.clone()), e.to_string())
        })?;
        let params: ReplicatorCameraParams = serde_json::from_slice(&bytes).map_err(|e| {
            DatasetError::new(
                "camera_params_invalid",
                Some(params_name.clone()),
                e.to_string(),
            )
            .at_line(e.line())
        })?;
        let (world_from_camera, intrinsics) =
            world_from_camera_from_replicator(&params).map_err(|e| {
                DatasetError::new("camera_params_invalid", Some(params_name.clone()), e)
            })?;
        let [width, height] = params.render_product_resolution;
        intrinsics.validate(width, height).map_err(|e| {
            DatasetError::new(
                "intrinsics_invalid",
                Some(params_name.clone()),
                e.to_string(),
            )
        })?;
        let rgb = root.join(format!("rgb_{id}.png"));
        if !rgb.is_file() {
            return Err(DatasetError::new(
                "file_missing",
                Some(format!("rgb_{id}.png")),
                format!("frame {id} has no image"),
            ));
        }
        let depth_path = root.join(format!("distance_to_image_plane_{id}.npy"));
        if !depth_path.is_file() {
            return Err(DatasetError::new(
                "file_missing",
                Some(format!("distance_to_image_plane_{id}.npy")),
                format!("frame {id} has no planar depth"),
            ));
        }
        camera.get_or_insert(CameraSpec {
            model: "pinhole".into(),
            width,
            height,
            fx: intrinsics.fx,
            fy: intrinsics.fy,
            cx: intrinsics.cx,
            cy: intrinsics.cy,
        });
        frames.push(Frame {
            name: format!("frame_{id}"),
            world_from_camera,
            intrinsics,
            width,
            height,
            rgb,
            depth: Some(DepthFile {
                path: depth_path,
                encoding: DepthEncoding::Npy,
                scale: params.meters_per_scene_unit,
                sigma_m: 0.0,
            }),
            space: None,
            storey: None,
            path: None,
            index: id.parse().ok(),
        });
    }
    let camera = camera
        .ok_or_else(|| DatasetError::new("dataset_empty", None, "no Replicator frames found"))?;
    let mut source = serde_json::Map::new();
    source.insert("renderer".into(), "isaac-sim replicator basicwriter".into());
    let manifest = Manifest {
        format: "bimloc-keyframes".into(),
        version: 1,
        role: Role::Keyframes,
        units: "m".into(),
        camera,
        depth: Some(super::dataset::DepthSpec {
            encoding: DepthEncoding::Npy,
            scale: 1.0,
            kind: "z".into(),
            sigma_m: 0.0,
        }),
        source,
        mesh: None,
    };
    let dataset = Dataset {
        root: root.to_path_buf(),
        manifest,
        frames,
        spaces: Vec::new(),
        mesh: None,
    };
    super::dataset::validate_files(&dataset)?;
    Ok(dataset)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::Point3;
    use nalgebra::Vector3;

    /// Builds Replicator matrices for a known OpenCV pose and checks the conversion returns it.
    #[test]
    fn round_trips_a_known_pose() {
        let truth = crate::synthetic::BoxRoom::look(Point3::new(2.0, 3.0, 1.6), 0.7, -0.2, 0.05);
        let meters_per_unit = 0.01; // the scene is in centimetres
        // USD camera: OpenCV rotation turned back by diag(1, -1, -1).
        let flip = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI);
        let world_from_usd = Isometry3::from_parts(
            Translation3::from(truth.position().coords / meters_per_unit),
            truth.orientation() * flip,
        );
        let view = world_from_usd.inverse().to_homogeneous(); // column-vector camera_from_world
        let mut stored = vec![0.0; 16];
        for r in 0..4 {
            for c in 0..4 {
                stored[r * 4 + c] = view[(c, r)]; // row-vector matrix M = view^T, row-major
            }
        }
        let (w, h) = (640u32, 480u32);
        let (fx, fy) = (554.0, 550.0);
        let mut projection = Matrix4::zeros();
        projection[(0, 0)] = 2.0 * fx / w as f64;
        projection[(1, 1)] = 2.0 * fy / h as f64;
        projection[(2, 2)] = -1.0;
        projection[(2, 3)] = -0.02;
        projection[(3, 2)] = -1.0;
        let mut stored_projection = vec![0.0; 16];
        for r in 0..4 {
            for c in 0..4 {
                stored_projection[r * 4 + c] = projection[(c, r)];
            }
        }
        let params = ReplicatorCameraParams {
            camera_view_transform: stored,
            camera_projection: stored_projection,
            render_product_resolution: [w, h],
            meters_per_scene_unit: meters_per_unit,
        };
        let (pose, k) = world_from_camera_from_replicator(&params).unwrap();
        assert!(
            pose.distance_to(&truth) < 1e-9,
            "position {:?} vs {:?}",
            pose.position(),
            truth.position()
        );
        assert!(pose.angle_to_deg(&truth) < 1e-7);
        assert!((k.fx - fx).abs() < 1e-9 && (k.fy - fy).abs() < 1e-9);
        assert_eq!((k.cx, k.cy), (319.5, 239.5));
    }

    #[test]
    fn refuses_a_non_rigid_view_matrix() {
        let mut view = vec![0.0; 16];
        view[0] = 2.0;
        view[5] = 1.0;
        view[10] = 1.0;
        view[15] = 1.0;
        let params = ReplicatorCameraParams {
            camera_view_transform: view,
            camera_projection: vec![1.0; 16],
            render_product_resolution: [64, 48],
            meters_per_scene_unit: 1.0,
        };
        assert!(
            world_from_camera_from_replicator(&params)
                .unwrap_err()
                .contains("orthonormal")
        );
    }
}
