//! An example solver: explicit heat diffusion on the generated lander, rendered in situ.
//!
//! Every rank generates the same lander and keeps its round-robin share of the clusters (as
//! `shellmarch render` deals pieces); seam vertices (shared global ids) agree through an
//! exchange over the communicator every step. Every `--every` steps the temperature goes to the
//! session (`set_field`) and a frame is written as `DIR/heat_NNNN.png`; nothing else is rebuilt.
//!
//! ```text
//! cargo build --release -p shellmarch-insitu --features mpi --example heat
//! mpirun -np 2 target/release/examples/heat --steps 40 --every 10 --out DIR
//! ```
//! (Without the `mpi` feature it runs as one process.)
//!
//! `--dump-step K` also writes the state of step K as `DIR/state.pvtu` (one piece per cluster),
//! a scene file `DIR/state.toml` with the same view, the session's frame as `DIR/session_K.exr`,
//! and renders the file with `shellmarch_render::render` — the function `shellmarch render`
//! runs — into `DIR/file_K.exr`: the two images must be the same bits.
//!
//! Lines starting `heat:` are for tests: one per frame on rank 0, one per rank at the end.

use clap::Parser;
use shellmarch_composite::Comm;
use shellmarch_generate::{lander, LanderParams, Partition};
use shellmarch_insitu::{
    Association, Backend, Config, Connectivity, Part, Positions, Session, SessionComm, View,
};
use shellmarch_mesh::{Cluster, ElemType, Field};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

#[derive(Parser)]
struct Args {
    /// Time steps to run.
    #[arg(long, default_value_t = 40)]
    steps: usize,
    /// Render every N steps (and at step 0).
    #[arg(long, default_value_t = 10)]
    every: usize,
    /// Output directory for the PNG sequence.
    #[arg(long)]
    out: PathBuf,
    /// Lander elements (all ranks together).
    #[arg(long, default_value_t = 20_000)]
    elements: usize,
    /// Clusters (dealt round robin to ranks).
    #[arg(long, default_value_t = 4)]
    clusters: usize,
    /// auto, vulkan or cpu.
    #[arg(long, default_value = "auto")]
    backend: String,
    /// Image width and height.
    #[arg(long, default_value_t = 320)]
    size: u32,
    /// Write the state of this step to a PVTU and check a frame of it against the file path.
    #[arg(long)]
    dump_step: Option<usize>,
    /// This rank hands over bad input first (a NaN position, an index out of range, a short
    /// field); every rank prints the error it gets and goes on.
    #[arg(long)]
    bad_input_rank: Option<usize>,
    /// Threads of the session's pool (0: one per core).
    #[arg(long, default_value_t = 0)]
    threads: usize,
}

/// The solver's part of the mesh: connectivity per type as flat arrays, as a solver keeps it.
struct Local {
    cluster: Cluster,
    tets: Vec<u32>,
    pyramids: Vec<u32>,
    wedges: Vec<u32>,
    hexes: Vec<u32>,
    xyz: Vec<f64>,
    /// Vertex neighbours (element edges), CSR.
    nb_off: Vec<usize>,
    nb: Vec<u32>,
    temp: Vec<f64>,
}

fn edges(c: &Cluster) -> (Vec<usize>, Vec<u32>) {
    let n = c.positions.len();
    let mut adj: Vec<Vec<u32>> = vec![Vec::new(); n];
    for t in ElemType::ALL {
        for i in 0..c.elements.count(t) {
            let v = c.elements.vertices(t, i);
            for f in t.faces() {
                for e in 0..f.len() {
                    let (a, b) = (v[f[e] as usize], v[f[(e + 1) % f.len()] as usize]);
                    adj[a as usize].push(b);
                    adj[b as usize].push(a);
                }
            }
        }
    }
    let mut off = vec![0];
    let mut nb = Vec::new();
    for mut a in adj {
        a.sort_unstable();
        a.dedup();
        nb.extend(a);
        off.push(nb.len());
    }
    (off, nb)
}

/// Every rank's (gid, value) pairs to every rank; returns what the others sent.
fn exchange(comm: &dyn Comm, mine: &[(u64, f64, f64)]) -> Vec<(u64, f64, f64)> {
    let n = comm.size();
    let bytes: Vec<u8> = mine
        .iter()
        .flat_map(|(g, a, b)| {
            let mut v = g.to_le_bytes().to_vec();
            v.extend(a.to_le_bytes());
            v.extend(b.to_le_bytes());
            v
        })
        .collect();
    let len = (bytes.len() as u64).to_le_bytes();
    let send: Vec<u8> = (0..n).flat_map(|_| len).collect();
    let mut recv = vec![0u8; 8 * n];
    comm.all_to_all_v(&send, &vec![8; n], &mut recv, &vec![8; n]);
    let sizes: Vec<usize> = recv
        .chunks_exact(8)
        .map(|c| u64::from_le_bytes(c.try_into().unwrap()) as usize)
        .collect();
    let send: Vec<u8> = (0..n).flat_map(|_| bytes.iter().copied()).collect();
    let mut recv = vec![0u8; sizes.iter().sum()];
    comm.all_to_all_v(&send, &vec![bytes.len(); n], &mut recv, &sizes);
    let me = comm.rank();
    let mut out = Vec::new();
    let mut off = 0;
    for (r, &s) in sizes.iter().enumerate() {
        if r != me {
            for c in recv[off..off + s].chunks_exact(24) {
                let g = u64::from_le_bytes(c[..8].try_into().unwrap());
                let a = f64::from_le_bytes(c[8..16].try_into().unwrap());
                let b = f64::from_le_bytes(c[16..].try_into().unwrap());
                out.push((g, a, b));
            }
        }
        off += s;
    }
    out
}

/// One explicit step: each vertex moves a fraction 0.4 towards the mean of its neighbours,
/// with the sums and counts of seam vertices added over every cluster that holds them.
fn step(comm: &dyn Comm, parts: &mut [Local], seam: &HashMap<u64, ()>) {
    let mut acc: HashMap<u64, (f64, f64)> = HashMap::new();
    let sums: Vec<Vec<(f64, f64)>> = parts
        .iter()
        .map(|p| {
            (0..p.temp.len())
                .map(|v| {
                    let ns = &p.nb[p.nb_off[v]..p.nb_off[v + 1]];
                    let s: f64 = ns.iter().map(|&n| p.temp[n as usize] - p.temp[v]).sum();
                    (s, ns.len() as f64)
                })
                .collect()
        })
        .collect();
    for (p, s) in parts.iter().zip(&sums) {
        for (v, &(a, b)) in s.iter().enumerate() {
            let g = p.cluster.global_ids[v];
            if seam.contains_key(&g) {
                let e = acc.entry(g).or_default();
                e.0 += a;
                e.1 += b;
            }
        }
    }
    let mine: Vec<(u64, f64, f64)> = acc.iter().map(|(&g, &(a, b))| (g, a, b)).collect();
    let mut total = acc.clone();
    for (g, a, b) in exchange(comm, &mine) {
        if let Some(e) = total.get_mut(&g) {
            e.0 += a;
            e.1 += b;
        }
    }
    for (p, s) in parts.iter_mut().zip(&sums) {
        for (v, &(a, b)) in s.iter().enumerate() {
            let g = p.cluster.global_ids[v];
            let (a, b) = total.get(&g).copied().unwrap_or((a, b));
            if b > 0.0 {
                p.temp[v] += 0.4 * a / b;
            }
        }
    }
}

fn write_pvtu(dir: &Path, n: usize) {
    let mut x = String::from(
        "<?xml version=\"1.0\"?>\n<VTKFile type=\"PUnstructuredGrid\" version=\"1.0\" byte_order=\"LittleEndian\" header_type=\"UInt64\">\n  <PUnstructuredGrid GhostLevel=\"0\">\n    <PPointData>\n      <PDataArray type=\"Float64\" Name=\"T\" NumberOfComponents=\"1\"/>\n      <PDataArray type=\"Int64\" Name=\"vtkOriginalPointIds\"/>\n    </PPointData>\n    <PCellData>\n    </PCellData>\n    <PPoints>\n      <PDataArray type=\"Float64\" NumberOfComponents=\"3\"/>\n    </PPoints>\n",
    );
    for i in 0..n {
        x.push_str(&format!("    <Piece Source=\"state_{i}.vtu\"/>\n"));
    }
    x.push_str("  </PUnstructuredGrid>\n</VTKFile>\n");
    std::fs::write(dir.join("state.pvtu"), x).unwrap();
}

fn main() {
    let a = Args::parse();
    #[cfg(feature = "mpi")]
    let universe = mpi::initialize().expect("MPI initialises once");
    #[cfg(feature = "mpi")]
    let world = {
        use mpi::topology::Communicator;
        universe.world().duplicate()
    };
    #[cfg(feature = "mpi")]
    let (sc, comm): (&dyn SessionComm, Box<dyn Comm>) = {
        use mpi::topology::Communicator;
        (
            &world,
            Box::new(shellmarch_composite::MpiComm::from_world(world.duplicate())),
        )
    };
    #[cfg(not(feature = "mpi"))]
    let (sc, comm): (&dyn SessionComm, Box<dyn Comm>) = (
        &shellmarch_composite::LocalComm,
        Box::new(shellmarch_composite::LocalComm),
    );
    let (rank, size) = (comm.rank(), comm.size());
    std::fs::create_dir_all(&a.out).unwrap();

    // The solver's state: this rank's clusters of the lander and a hot spot near its nose.
    let mesh = lander(&LanderParams {
        elements: a.elements,
        clusters: a.clusters,
        partition: Partition::Graph,
        seed: 1,
    })
    .expect("lander");
    let b = mesh.bounds().expect("non-empty");
    let hot = [
        b[0] + 0.25 * (b[3] - b[0]),
        0.5 * (b[1] + b[4]),
        0.5 * (b[2] + b[5]),
    ];
    let r2 = (0.15 * (b[3] - b[0])).powi(2);
    let mut parts: Vec<Local> = mesh
        .clusters
        .into_iter()
        .enumerate()
        .filter(|(k, _)| k % size == rank)
        .map(|(_, c)| {
            let flat = |v: &[u32]| v.to_vec();
            let (nb_off, nb) = edges(&c);
            let temp = c
                .positions
                .iter()
                .map(|p| {
                    (-((p[0] - hot[0]).powi(2) + (p[1] - hot[1]).powi(2) + (p[2] - hot[2]).powi(2))
                        / r2)
                        .exp()
                })
                .collect();
            Local {
                tets: flat(c.elements.tets.as_flattened()),
                pyramids: flat(c.elements.pyramids.as_flattened()),
                wedges: flat(c.elements.wedges.as_flattened()),
                hexes: flat(c.elements.hexes.as_flattened()),
                xyz: c.positions.as_flattened().to_vec(),
                cluster: c,
                nb_off,
                nb,
                temp,
            }
        })
        .collect();
    // Seam vertices: global ids held by more than one cluster (here or on other ranks).
    let mut count: HashMap<u64, u32> = HashMap::new();
    for p in &parts {
        for &g in &p.cluster.global_ids {
            *count.entry(g).or_default() += 1;
        }
    }
    let mine: Vec<(u64, f64, f64)> = count.keys().map(|&g| (g, 0.0, 0.0)).collect();
    for (g, _, _) in exchange(comm.as_ref(), &mine) {
        if let Some(c) = count.get_mut(&g) {
            *c += 1;
        }
    }
    let seam: HashMap<u64, ()> = count
        .into_iter()
        .filter(|&(_, c)| c > 1)
        .map(|(g, _)| (g, ()))
        .collect();

    let backend = match a.backend.as_str() {
        "cpu" => Backend::Cpu,
        "vulkan" => Backend::Vulkan,
        _ => Backend::Auto,
    };
    let cfg = Config {
        backend,
        threads: (a.threads > 0).then_some(a.threads),
        name: "heat".into(),
        ..Config::default()
    };
    let mut session = Session::new(sc, cfg).expect("session");
    let mesh_parts: Vec<Part> = parts
        .iter()
        .map(|p| Part {
            global_ids: Some(&p.cluster.global_ids),
            ..Part::new(
                p.cluster.id,
                Positions::F64(&p.xyz),
                Connectivity::ByType {
                    tets: &p.tets,
                    pyramids: &p.pyramids,
                    wedges: &p.wedges,
                    hexes: &p.hexes,
                },
            )
        })
        .collect();
    let report = |what: &str, r: Result<(), shellmarch_insitu::Error>| {
        let e = r.expect_err("bad input on one rank fails on every rank");
        let mut msg = e.to_string();
        let mut src = std::error::Error::source(&e);
        while let Some(s) = src {
            msg.push_str(&format!(": {s}"));
            src = s.source();
        }
        println!("heat: bad input ({what}) rank {rank}: {msg}");
    };
    if let Some(bad) = a.bad_input_rank {
        // A NaN coordinate in the first part's vertex 3.
        let mut xyz = parts[0].xyz.clone();
        xyz[3 * 3 + 1] = f64::NAN;
        let mut tets = parts[0].tets.clone();
        if let Some(t) = tets.first_mut() {
            *t = parts[0].cluster.positions.len() as u32;
        }
        for (what, field) in [("nan", false), ("index", false), ("short field", true)] {
            if field {
                session.set_mesh(&mesh_parts).expect("set_mesh");
                let short = &parts[0].temp[..parts[0].temp.len() - usize::from(rank == bad)];
                let mut values: Vec<&[f64]> = parts.iter().map(|p| &p.temp[..]).collect();
                values[0] = short;
                report(what, session.set_field("T", Association::Point, &values));
                continue;
            }
            let mut bad_parts = mesh_parts.clone();
            if rank == bad {
                if what == "nan" {
                    bad_parts[0].positions = Positions::F64(&xyz);
                } else if let Connectivity::ByType {
                    pyramids,
                    wedges,
                    hexes,
                    ..
                } = bad_parts[0].connectivity
                {
                    bad_parts[0].connectivity = Connectivity::ByType {
                        tets: &tets,
                        pyramids,
                        wedges,
                        hexes,
                    };
                }
            }
            report(what, session.set_mesh(&bad_parts));
        }
    }
    session.set_mesh(&mesh_parts).expect("set_mesh");
    drop(mesh_parts);
    let c = [
        0.5 * (b[0] + b[3]),
        0.5 * (b[1] + b[4]),
        0.5 * (b[2] + b[5]),
    ];
    let r = 0.5 * ((b[3] - b[0]).powi(2) + (b[4] - b[1]).powi(2) + (b[5] - b[2]).powi(2)).sqrt();
    let eye = [c[0] + 1.6 * r, c[1] - 2.4 * r, c[2] + 1.2 * r];
    let view = View::builder()
        .camera(eye, c)
        .size(a.size, a.size)
        .preset("Cool to Warm")
        .range(0.0, 1.0)
        .unit_distance(0.05 * r)
        .build()
        .expect("view");
    if rank == 0 {
        println!(
            "heat: set_mesh {:.3} s on {size} rank(s), backend {}",
            session.timings()["set_mesh"],
            session.backend().unwrap_or("?")
        );
    }
    for s in 0..=a.steps {
        if s % a.every.max(1) == 0 || Some(s) == a.dump_step {
            let values: Vec<&[f64]> = parts.iter().map(|p| &p.temp[..]).collect();
            session
                .set_field("T", Association::Point, &values)
                .expect("set_field");
            let frame = session.render(&view).expect("render");
            let png = a.out.join(format!("heat_{s:04}.png"));
            if s % a.every.max(1) == 0 {
                frame.write_png(&png).expect("png");
            }
            if let Some(img) = frame.image() {
                let sum: f64 = img.rgba.iter().map(|p| p[0] as f64 + p[3] as f64).sum();
                println!(
                    "heat: frame step {s} sum {sum:.9e} frame_s {:.4} png {}",
                    frame.timings["frame"],
                    png.display()
                );
            }
            if Some(s) == a.dump_step {
                dump(
                    &a,
                    s,
                    &parts,
                    &frame,
                    &view_scene(eye, c, a.size, r),
                    comm.as_ref(),
                );
            }
        }
        if s < a.steps {
            step(comm.as_ref(), &mut parts, &seam);
        }
    }
    let k = session.counters();
    println!(
        "heat: rank {rank} clusters {} topology_builds {} bvh_builds {} scalar_updates {} frames {} first_upload {:?}",
        parts.len(),
        k.topology_builds,
        k.bvh_builds,
        k.scalar_updates,
        k.frames,
        session.timings().get("first_upload")
    );
    drop(session);
}

/// The scene file of the view (CPU backend, every fragment), for the file path.
fn view_scene(eye: [f64; 3], target: [f64; 3], size: u32, r: f64) -> String {
    format!(
        "[mesh]\npath = \"state.pvtu\"\nfield = \"T\"\n[camera]\neye = {eye:?}\ntarget = {target:?}\nwidth = {size}\nheight = {size}\n[transfer_function]\npreset = \"Cool to Warm\"\nrange = [0.0, 1.0]\nunit_distance = {:?}\n[render]\nbackend = \"cpu\"\nfragments = \"all\"\n",
        0.05 * r
    )
}

/// Writes this step's state and the session's frame, then renders the file as `shellmarch
/// render` does.
fn dump(
    a: &Args,
    s: usize,
    parts: &[Local],
    frame: &shellmarch_insitu::Frame,
    scene: &str,
    comm: &dyn Comm,
) {
    let (rank, size) = (comm.rank(), comm.size());
    let total = a.clusters;
    for (j, p) in parts.iter().enumerate() {
        let k = rank + j * size;
        let mut c = p.cluster.clone();
        c.global_id_source = shellmarch_mesh::GlobalIdSource::File;
        c.fields = vec![Field::scalar("T", Association::Point, p.temp.clone())];
        shellmarch_ingest::write_vtu(
            &a.out.join(format!("state_{k}.vtu")),
            &c,
            &Default::default(),
        )
        .expect("vtu");
    }
    if rank == 0 {
        write_pvtu(&a.out, total);
        std::fs::write(a.out.join("state.toml"), scene).unwrap();
        frame
            .write_exr(&a.out.join(format!("session_{s}.exr")))
            .expect("exr");
    }
    // Every rank's pieces are written before any rank reads them.
    comm.all_reduce_max_u32(0);
    let sc = shellmarch_render::scene::Scene::load(&a.out.join("state.toml")).expect("scene");
    let opts = shellmarch_render::RenderOptions {
        exr: Some(a.out.join(format!("file_{s}.exr"))),
        ..Default::default()
    };
    shellmarch_render::render(&sc, comm, &opts).expect("render the file");
    if rank == 0 {
        println!("heat: dumped step {s}");
    }
}
