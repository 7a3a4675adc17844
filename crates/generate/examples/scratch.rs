use shellmarch_generate::*;
fn main() {
    let n: usize = std::env::args()
        .nth(1)
        .map(|s| s.parse().unwrap())
        .unwrap_or(5000);
    let p = LanderParams {
        elements: n,
        clusters: 3,
        partition: Partition::Graph,
        seed: 7,
    };
    let m = lander(&p).unwrap();
    let r = m.validate();
    println!("{:?}", r);
    println!("{:?}", lander_stats(&p));
    for &(c, t, i) in &r.inverted_examples {
        let cl = &m.clusters[c as usize];
        let v = cl.elements.vertices(t, i);
        let g: Vec<u64> = v.iter().map(|&x| cl.global_ids[x as usize]).collect();
        println!("{t:?} {i} {:?} vol {}", g, cl.element_volume(t, i));
    }
}
