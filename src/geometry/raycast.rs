//! Ray casting a [`Mesh`]: the first surface along a ray, and depth images at any pose.
//!
//! A bounding volume hierarchy over the triangles (split at the median centroid of the longest
//! axis of each node's centroid bounds, at most [`LEAF_SIZE`] triangles a leaf), traversed
//! nearer child first with a stack, and Möller-Trumbore intersection counting both sides of a
//! triangle (a wall is seen from either room). Coordinates are f64: IFC projects may sit far
//! from their origin.

use nalgebra::{Point3, Vector3};
use rayon::prelude::*;

use super::mesh::Mesh;
use super::{Intrinsics, WorldFromCamera};

/// Most triangles in a leaf.
const LEAF_SIZE: usize = 4;

#[derive(Debug, Clone, Copy)]
struct Aabb {
    min: [f64; 3],
    max: [f64; 3],
}

impl Aabb {
    const EMPTY: Self = Self {
        min: [f64::INFINITY; 3],
        max: [f64::NEG_INFINITY; 3],
    };

    fn grow(&mut self, p: &[f64; 3]) {
        for ((lo, hi), &c) in self.min.iter_mut().zip(self.max.iter_mut()).zip(p) {
            *lo = lo.min(c);
            *hi = hi.max(c);
        }
    }

    fn union(&mut self, o: &Aabb) {
        self.grow(&o.min);
        self.grow(&o.max);
    }

    /// Entry distance of the ray into the box, if it enters before `t_max`.
    fn enter(&self, origin: &[f64; 3], inv_dir: &[f64; 3], t_max: f64) -> Option<f64> {
        let (mut t0, mut t1) = (0.0f64, t_max);
        for a in 0..3 {
            let lo = (self.min[a] - origin[a]) * inv_dir[a];
            let hi = (self.max[a] - origin[a]) * inv_dir[a];
            let (lo, hi) = if lo <= hi { (lo, hi) } else { (hi, lo) };
            // NaN (0 * inf on a slab boundary) keeps the bound as it was.
            t0 = if lo > t0 { lo } else { t0 };
            t1 = if hi < t1 { hi } else { t1 };
            if t0 > t1 {
                return None;
            }
        }
        Some(t0)
    }
}

#[derive(Debug, Clone, Copy)]
struct Node {
    bounds: Aabb,
    /// Leaf: first triangle in `order`; inner: the right child (the left one is next).
    index: u32,
    /// Triangles of a leaf; 0 for an inner node.
    count: u32,
}

/// A triangle for intersection: a vertex and its two edges.
#[derive(Debug, Clone, Copy)]
struct Tri {
    v0: [f64; 3],
    e1: [f64; 3],
    e2: [f64; 3],
}

/// Where a ray meets the mesh.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Hit {
    /// Distance along the ray in units of its direction's length.
    pub t: f64,
    /// Index of the triangle in the mesh.
    pub triangle: usize,
}

/// What a camera at some point sees of a surface point ([`RayCaster::sight`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Sight {
    /// The first surface along the ray lies within the tolerance of the point.
    Seen,
    /// A surface lies more than the tolerance before the point.
    Hidden,
    /// No surface within the tolerance of the point, none before it (or the point is the
    /// origin).
    Missed,
}

/// A mesh ready to ray-cast.
#[derive(Debug, Clone)]
pub struct RayCaster {
    nodes: Vec<Node>,
    /// Triangles in leaf order.
    tris: Vec<Tri>,
    /// Mesh triangle index of each entry of `tris`.
    order: Vec<u32>,
}

fn sub(a: &[f64; 3], b: &[f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn cross(a: &[f64; 3], b: &[f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

fn dot(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

impl Tri {
    /// Möller-Trumbore; both sides count.
    fn intersect(&self, origin: &[f64; 3], dir: &[f64; 3]) -> Option<f64> {
        let p = cross(dir, &self.e2);
        let det = dot(&self.e1, &p);
        if det.abs() < 1e-14 {
            return None;
        }
        let inv = 1.0 / det;
        let s = sub(origin, &self.v0);
        let u = dot(&s, &p) * inv;
        if !(0.0..=1.0).contains(&u) {
            return None;
        }
        let q = cross(&s, &self.e1);
        let v = dot(dir, &q) * inv;
        if v < 0.0 || u + v > 1.0 {
            return None;
        }
        let t = dot(&self.e2, &q) * inv;
        (t > 0.0).then_some(t)
    }
}

impl RayCaster {
    /// Builds the hierarchy; degenerate (zero-area) triangles are left out.
    pub fn new(mesh: &Mesh) -> Self {
        let mut tris = Vec::with_capacity(mesh.triangles.len());
        let mut order = Vec::with_capacity(mesh.triangles.len());
        let mut boxes = Vec::with_capacity(mesh.triangles.len());
        let mut centroids = Vec::with_capacity(mesh.triangles.len());
        for (i, t) in mesh.triangles.iter().enumerate() {
            let [a, b, c] = t.map(|k| {
                let v = mesh.vertices[k as usize];
                [v.x, v.y, v.z]
            });
            let (e1, e2) = (sub(&b, &a), sub(&c, &a));
            let n = cross(&e1, &e2);
            if dot(&n, &n) < 1e-24 {
                continue;
            }
            let mut bounds = Aabb::EMPTY;
            for p in [&a, &b, &c] {
                bounds.grow(p);
            }
            tris.push(Tri { v0: a, e1, e2 });
            order.push(i as u32);
            boxes.push(bounds);
            centroids.push([0, 1, 2].map(|k| (a[k] + b[k] + c[k]) / 3.0));
        }
        let mut items: Vec<u32> = (0..tris.len() as u32).collect();
        let mut nodes = Vec::with_capacity(2 * tris.len() / LEAF_SIZE + 1);
        if !items.is_empty() {
            build(&mut nodes, &mut items, 0, &boxes, &centroids);
        }
        Self {
            nodes,
            tris: items.iter().map(|&i| tris[i as usize]).collect(),
            order: items.iter().map(|&i| order[i as usize]).collect(),
        }
    }

    /// The first surface along `origin + t * dir` with `0 < t < t_max`.
    pub fn first_hit(&self, origin: &Point3<f64>, dir: &Vector3<f64>, t_max: f64) -> Option<Hit> {
        if self.nodes.is_empty() {
            return None;
        }
        let o = [origin.x, origin.y, origin.z];
        let d = [dir.x, dir.y, dir.z];
        let inv = d.map(|c| 1.0 / c);
        let mut best: Option<Hit> = None;
        let mut limit = t_max;
        let mut stack: Vec<(u32, f64)> = Vec::with_capacity(64);
        if let Some(t) = self.nodes[0].bounds.enter(&o, &inv, limit) {
            stack.push((0, t));
        }
        while let Some((n, t_enter)) = stack.pop() {
            if t_enter > limit {
                continue;
            }
            let node = &self.nodes[n as usize];
            if node.count > 0 {
                let first = node.index as usize;
                for k in first..first + node.count as usize {
                    if let Some(t) = self.tris[k].intersect(&o, &d)
                        && t < limit
                    {
                        limit = t;
                        best = Some(Hit {
                            t,
                            triangle: self.order[k] as usize,
                        });
                    }
                }
                continue;
            }
            let (left, right) = (n + 1, node.index);
            let tl = self.nodes[left as usize].bounds.enter(&o, &inv, limit);
            let tr = self.nodes[right as usize].bounds.enter(&o, &inv, limit);
            // Push the farther child first so that the nearer one is popped next.
            match (tl, tr) {
                (Some(a), Some(b)) if a <= b => {
                    stack.push((right, b));
                    stack.push((left, a));
                }
                (Some(a), Some(b)) => {
                    stack.push((left, a));
                    stack.push((right, b));
                }
                (Some(a), None) => stack.push((left, a)),
                (None, Some(b)) => stack.push((right, b)),
                (None, None) => {}
            }
        }
        best
    }

    /// Whether `point` is the first surface seen from `origin`: the first hit along the ray to
    /// it, up to `tolerance_m` (or `tolerance_share` of the distance, when more) behind it,
    /// within that tolerance of it, or before it, or none.
    pub fn sight(
        &self,
        origin: &Point3<f64>,
        point: &Point3<f64>,
        tolerance_m: f64,
        tolerance_share: f64,
    ) -> Sight {
        let ray = point - origin;
        let distance = ray.norm();
        if distance < 1e-6 {
            return Sight::Missed;
        }
        let tolerance = tolerance_m.max(tolerance_share * distance);
        match self.first_hit(origin, &(ray / distance), distance + tolerance) {
            Some(hit) if hit.t >= distance - tolerance => Sight::Seen,
            Some(_) => Sight::Hidden,
            None => Sight::Missed,
        }
    }

    /// Planar depth (metres along the optical axis; 0 where nothing is hit within `max_depth`)
    /// of a `width` x `height` image seen by a camera at `pose`, row-major.
    pub fn depth_image(
        &self,
        pose: &WorldFromCamera,
        intrinsics: &Intrinsics,
        width: u32,
        height: u32,
        max_depth: f64,
    ) -> Vec<f32> {
        let rotation = pose.orientation();
        let origin = pose.position();
        (0..height)
            .into_par_iter()
            .flat_map_iter(|v| {
                (0..width).map(move |u| {
                    // A camera-frame direction with z = 1: the hit's t is its planar depth.
                    let uv = nalgebra::Point2::new(u as f64, v as f64);
                    let dir = rotation * intrinsics.back_project(&uv, 1.0).coords;
                    self.first_hit(&origin, &dir, max_depth)
                        .map_or(0.0, |h| h.t as f32)
                })
            })
            .collect()
    }

    /// Triangles in the hierarchy (degenerate ones are not).
    pub fn triangles(&self) -> usize {
        self.tris.len()
    }

    /// Bytes the hierarchy holds, about.
    pub fn approx_bytes(&self) -> usize {
        self.nodes.len() * std::mem::size_of::<Node>()
            + self.tris.len() * (std::mem::size_of::<Tri>() + 4)
    }
}

fn build(
    nodes: &mut Vec<Node>,
    items: &mut [u32],
    first: usize,
    boxes: &[Aabb],
    centroids: &[[f64; 3]],
) -> u32 {
    let mut bounds = Aabb::EMPTY;
    let mut spread = Aabb::EMPTY;
    for &i in items.iter() {
        bounds.union(&boxes[i as usize]);
        spread.grow(&centroids[i as usize]);
    }
    let me = nodes.len() as u32;
    nodes.push(Node {
        bounds,
        index: first as u32,
        count: items.len() as u32,
    });
    let extent = sub(&spread.max, &spread.min);
    let axis = (0..3)
        .max_by(|&a, &b| extent[a].total_cmp(&extent[b]))
        .expect("3 axes");
    if items.len() <= LEAF_SIZE || extent[axis] <= 0.0 {
        return me;
    }
    let mid = items.len() / 2;
    items.select_nth_unstable_by(mid, |&a, &b| {
        centroids[a as usize][axis].total_cmp(&centroids[b as usize][axis])
    });
    let (left, right) = items.split_at_mut(mid);
    build(nodes, left, first, boxes, centroids);
    let right_index = build(nodes, right, first + mid, boxes, centroids);
    nodes[me as usize].index = right_index;
    nodes[me as usize].count = 0;
    me
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synthetic::{BoxRoom, Rng, random_direction};

    fn brute_force(mesh: &Mesh, origin: &Point3<f64>, dir: &Vector3<f64>) -> Option<f64> {
        let o = [origin.x, origin.y, origin.z];
        let d = [dir.x, dir.y, dir.z];
        mesh.triangles
            .iter()
            .filter_map(|t| {
                let [a, b, c] = t.map(|k| {
                    let v = mesh.vertices[k as usize];
                    [v.x, v.y, v.z]
                });
                Tri {
                    v0: a,
                    e1: sub(&b, &a),
                    e2: sub(&c, &a),
                }
                .intersect(&o, &d)
            })
            .min_by(f64::total_cmp)
    }

    /// Seeded random triangles: the hierarchy finds the same first hit as trying every one.
    #[test]
    fn first_hit_agrees_with_trying_every_triangle() {
        let mut rng = Rng::new(11);
        let mut mesh = Mesh::default();
        for t in 0..2000u32 {
            let c = Point3::new(
                rng.range(-10.0, 10.0),
                rng.range(-10.0, 10.0),
                rng.range(0.0, 6.0),
            );
            for _ in 0..3 {
                mesh.vertices
                    .push(c + random_direction(&mut rng) * rng.range(0.05, 0.8));
            }
            mesh.triangles.push([3 * t, 3 * t + 1, 3 * t + 2]);
            mesh.elements.push(t);
        }
        let caster = RayCaster::new(&mesh);
        let mut hits = 0;
        for _ in 0..3000 {
            let origin = Point3::new(
                rng.range(-12.0, 12.0),
                rng.range(-12.0, 12.0),
                rng.range(-1.0, 7.0),
            );
            let dir = random_direction(&mut rng) * rng.range(0.5, 2.0);
            let fast = caster.first_hit(&origin, &dir, 1e9).map(|h| h.t);
            let slow = brute_force(&mesh, &origin, &dir);
            match (fast, slow) {
                (Some(a), Some(b)) => {
                    hits += 1;
                    assert!((a - b).abs() < 1e-9, "{a} vs {b}");
                }
                (None, None) => {}
                other => panic!("hierarchy and brute force disagree: {other:?}"),
            }
        }
        assert!(hits > 300, "only {hits} rays hit: the test checks little");
    }

    /// The box room's mesh gives the depth that the synthetic renderer computes.
    #[test]
    fn depth_image_of_the_box_room_matches_the_synthetic_render() {
        let room = BoxRoom::standard(3);
        let mut mesh = Mesh::default();
        mesh.push_box(room.min, room.max, 1);
        let caster = RayCaster::new(&mesh);
        let intrinsics = Intrinsics {
            fx: 200.0,
            fy: 200.0,
            cx: 79.5,
            cy: 59.5,
        };
        let pose = BoxRoom::look(Point3::new(1.0, 0.5, 1.4), 0.7, -0.2, 0.05);
        let rendered = room.render(&pose, &intrinsics, 160, 120, 1);
        let depth = caster.depth_image(&pose, &intrinsics, 160, 120, 100.0);
        let worst = depth
            .iter()
            .zip(rendered.depth_m.iter())
            .map(|(a, b)| (*a as f64 - *b as f64).abs())
            .fold(0.0, f64::max);
        assert!(worst < 1e-4, "worst depth difference {worst} m");
    }
}
