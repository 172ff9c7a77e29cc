//! Scratch: trace one episode.
use surgmoe_sim::expert::{Expert, ExpertParams};
use surgmoe_sim::scene::{Condition, EpisodeSpec};
use surgmoe_sim::world::World;

fn main() {
    let trial: usize = std::env::args().nth(1).and_then(|s| s.parse().ok()).unwrap_or(0);
    let spec = EpisodeSpec::evaluation(Condition::Id, trial, 7);
    let mut world = World::new(spec).unwrap();
    let mut expert = Expert::new(ExpertParams::default(), 7);
    for f in 0..600 {
        let step = expert.act(&world);
        let r = world.step(&step.executed);
        let s = world.span_straightness();
        if f % 5 == 0 || f > 185 || r.robot_event != surgmoe_sim::grasp::GraspEvent::None || r.surgeon_event != surgmoe_sim::grasp::GraspEvent::None {
            println!("{f} {:?} surgeon {:?} ev {:?}/{:?} tip {:.3?} F_robot {:.2} F_surg {:.2} T {:?} S {:?}",
                step.phase, world.surgeon.stage, r.robot_event, r.surgeon_event, world.robot.tip().as_slice(),
                world.robot.grasper.force_n(&world.chain), world.surgeon.grasper.force_n(&world.chain),
                world.span_tension_n().map(|t| (t*100.0).round()/100.0), s.map(|s| ((s.chord_over_arc*1000.0).round()/1000.0, (s.max_turn_rad*100.0).round()/100.0)));
        }
        if expert.done() || expert.failure.is_some() {
            println!("end {:?}", expert.failure);
            if let Some((a, b)) = world.grasped_span() {
                let pts = &world.chain.positions[a..=b];
                let turns: Vec<f64> = pts.windows(3).map(|w| { let u = (w[1]-w[0]).normalize(); let v = (w[2]-w[1]).normalize(); (u.dot(&v).clamp(-1.0,1.0).acos()*100.0).round()/100.0 }).collect();
                println!("span {a}..{b} turns {turns:?}");
                println!("z {:?}", pts.iter().map(|p| (p.z*1000.0).round()).collect::<Vec<_>>());
            }
            break;
        }
    }
}
