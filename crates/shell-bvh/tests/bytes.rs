//! The shell BVH's count of its bytes against the heap it really keeps (a counting global
//! allocator, so this file is its own test binary with one test): the tree only, no
//! per-triangle copy of the vertices.

use shellmarch_shell_bvh::ShellBvh;
use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicIsize, Ordering};

/// Live heap bytes of the process.
static LIVE: AtomicIsize = AtomicIsize::new(0);

struct Counting;

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        let p = unsafe { System.alloc(l) };
        if !p.is_null() {
            LIVE.fetch_add(l.size() as isize, Ordering::SeqCst);
        }
        p
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        unsafe { System.dealloc(p, l) };
        LIVE.fetch_sub(l.size() as isize, Ordering::SeqCst);
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, new: usize) -> *mut u8 {
        let q = unsafe { System.realloc(p, l, new) };
        if !q.is_null() {
            LIVE.fetch_add(new as isize - l.size() as isize, Ordering::SeqCst);
        }
        q
    }
}

#[global_allocator]
static ALLOC: Counting = Counting;

/// A closed lat-long sphere of `2·n·n` triangles (more than the build's serial threshold for
/// n = 100, so the parallel paths run), counter-clockwise from outside.
fn sphere(n: usize) -> (Vec<[f64; 3]>, Vec<[u32; 3]>) {
    let mut p = Vec::new();
    for i in 0..=n {
        for j in 0..=n {
            let th = std::f64::consts::PI * i as f64 / n as f64;
            let ph = 2.0 * std::f64::consts::PI * j as f64 / n as f64;
            p.push([th.sin() * ph.cos(), th.sin() * ph.sin(), th.cos()]);
        }
    }
    let id = |i: usize, j: usize| (i * (n + 1) + j) as u32;
    let mut t = Vec::new();
    for i in 0..n {
        for j in 0..n {
            t.push([id(i, j), id(i + 1, j), id(i + 1, j + 1)]);
            t.push([id(i, j), id(i + 1, j + 1), id(i, j + 1)]);
        }
    }
    (p, t)
}

#[test]
fn the_counted_bytes_are_the_heap_the_tree_keeps() {
    let (p, t) = sphere(100);
    // A first build starts the rayon pool and whatever the builder keeps once per process.
    drop(ShellBvh::build(&p, &t));
    let before = LIVE.load(Ordering::SeqCst);
    let mut bvh = ShellBvh::build(&p, &t);
    let kept = (LIVE.load(Ordering::SeqCst) - before) as usize;
    let n = t.len();
    println!(
        "{n} triangles: kept {kept} B ({:.1} B/triangle), counted {} B, {} nodes",
        kept as f64 / n as f64,
        bvh.bytes(),
        bvh.node_count()
    );
    // The count is the heap the tree holds, up to a page of allocations that are not the
    // tree's (the test harness, rayon's bookkeeping) either way.
    assert!(
        kept.abs_diff(bvh.bytes()) <= 4096,
        "kept {kept} B, counted {} B",
        bvh.bytes()
    );
    // A copy of the triangles' three f64 vertices alone would keep 72 B per triangle.
    assert!(kept < 72 * n, "kept {kept} B for {n} triangles");
    // A refit over moved vertices keeps nothing more (its work space is freed).
    let moved: Vec<[f64; 3]> = p.iter().map(|q| q.map(|x| 1.1 * x + 0.3)).collect();
    let (at, counted) = (LIVE.load(Ordering::SeqCst), bvh.bytes());
    bvh.refit(&moved, &t).unwrap();
    let grown = LIVE.load(Ordering::SeqCst) - at;
    assert!(grown.abs() <= 4096, "the refit kept {grown} B more");
    assert_eq!(bvh.bytes(), counted, "the refit changed the count");
}
