//! Writes 256x256 frames of one expert episode for people to look at, every 2 s and the last:
//! `cargo run --release -p sim --example frames -- GARMENT PREF SEED OUT_DIR`.
fn main() {
    let a: Vec<String> = std::env::args().collect();
    let task = sim::TaskLibrary::builtin().task(&a[1], &a[2]).unwrap();
    let seed: u64 = a[3].parse().unwrap();
    let out = std::path::PathBuf::from(&a[4]);
    std::fs::create_dir_all(&out).unwrap();
    let mut expert = sim::Expert::new(&task, seed);
    let save = |rig: &sim::SimRig, tag: &str| {
        for cam in task.cameras() {
            let rgb = rig.render(cam, 256, 256).unwrap();
            let file = std::fs::File::create(out.join(format!("{tag}_{cam}.png"))).unwrap();
            let mut enc = png::Encoder::new(file, 256, 256);
            enc.set_color(png::ColorType::Rgb);
            enc.set_depth(png::BitDepth::Eight);
            enc.write_header().unwrap().write_image_data(&rgb).unwrap();
        }
    };
    let r = sim::run_episode(
        &task,
        seed,
        sim::SimOptions::default(),
        &mut |rig| expert.act(rig),
        &mut |rig, _| {
            if rig.tick() % 20 == 0 || rig.is_done() {
                save(rig, &format!("t{:04}", rig.tick()));
            }
        },
    );
    println!("{} {:?}", r.score.score, r.score.end_detail);
}
