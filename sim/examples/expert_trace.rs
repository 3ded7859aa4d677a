//! Prints a per-tick trace of one expert episode: `expert_trace GARMENT PREF SEED`.
use rig::ArmSide;
fn main() {
    let a: Vec<String> = std::env::args().collect();
    let task = sim::TaskLibrary::builtin().task(&a[1], &a[2]).unwrap();
    let seed: u64 = a[3].parse().unwrap();
    let mut rig = sim::SimRig::new(&task, seed, sim::SimOptions::default());
    let mut expert = sim::Expert::new(&task, seed);
    let mut filter = rig::SafetyFilter::new(rig::Robot::description(&rig));
    let lm: Vec<usize> = (0..task.garment.landmarks.len())
        .map(|l| rig.scorer().landmark_particle(l))
        .collect();
    while !rig.is_done() && !expert.is_done(&rig) {
        let cmd = expert.act(&rig);
        rig.drive(&mut filter, &cmd);
        let mut line = format!("{:5.1} {:8}", rig.time_s(), expert.phase_name());
        for side in task.garment.arms.iter().copied() {
            let arm = rig.arm(side);
            let c = cmd.arms.get(side);
            line += &format!(
                " | {} pos {:6.3} {:6.3} {:6.3} cmd {:6.3} {:6.3} {:6.3} g {:.2} acc {:4.1} hold {}",
                side,
                arm.pose.position[0],
                arm.pose.position[1],
                arm.pose.position[2],
                c.target.position[0],
                c.target.position[1],
                c.target.position[2],
                arm.gripper,
                arm.peak_acceleration,
                rig.holding(side) as u8
            );
        }
        for (l, (name, _)) in task.garment.landmarks.iter().enumerate() {
            let p = rig.cloth().pos[lm[l]];
            line += &format!(
                " {}=({:.2},{:.2},{:.3})",
                &name[..name.len().min(8)],
                p[0],
                p[1],
                p[2]
            );
        }
        println!("{line}");
    }
    for e in &rig.score().events {
        println!("{e}");
    }
    let _ = ArmSide::Left;
}
