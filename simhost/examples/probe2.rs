use simhost::safety::SafetyFacts;
use simhost::sim::*;
fn main() {
    let scene = r#"<mujoco model="probe">
<option timestep="0.002" noslip_iterations="5" noslip_tolerance="0"/>
<worldbody>
<geom name="floor" size="3 3 0.01" type="plane"/>
<body name="block" pos="0.5 0 .02"><freejoint name="block"/><geom name="block" type="box" size=".02 .02 .02" mass="0.1"/></body>
</worldbody></mujoco>"#;
    let mut sim = Sim::from_scene("probe", scene).unwrap();
    sim.reset_home();
    let mut tgt = PoseTarget {
        pos: sim.tcp_pos(),
        quat: sim.tcp_quat(),
        grip: 0.0,
    };
    tgt.pos.z = 0.03;
    tgt.pos.x = 0.5;
    let mut f = SafetyFacts::default();
    for i in 0..12 {
        sim.control_step_with(&tgt, &mut f, 5);
        println!(
            "{i} tcp {:?} ncon {}",
            sim.tcp_pos(),
            sim.contacts().count()
        );
        for (a, b, d) in sim.contacts() {
            let n = |g| {
                sim.model
                    .id_to_name(mujoco_rs::prelude::MjtObjBase::mjOBJ_GEOM, g)
                    .unwrap_or("?")
                    .to_string()
            };
            println!(
                "   {}:{} {} {:?}",
                n(a),
                n(b),
                d,
                (sim.geom_owner(a), sim.geom_owner(b))
            );
        }
    }
}
