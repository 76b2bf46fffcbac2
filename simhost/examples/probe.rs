use simhost::{Env, EnvConfig, TaskId};
fn main() {
    let task: TaskId = std::env::args()
        .nth(1)
        .unwrap_or("pick-cube".into())
        .parse()
        .unwrap();
    let n: usize = std::env::args()
        .nth(2)
        .map(|s| s.parse().unwrap())
        .unwrap_or(10);
    let disturb = std::env::args().nth(3).is_some();
    let mut cfg = EnvConfig::new(task, 7);
    cfg.disturb = disturb;
    let mut env = Env::new(cfg).unwrap();
    let mut a = vec![0.0f32; env.spec().action.dim()];
    let mut succ = 0;
    for ep in 0..n {
        env.reset();
        loop {
            env.expert_action(&mut a);
            let o = env.step(&a).unwrap();
            if n <= 3 {
                let ob = env.obs();
                println!(
                    "{} a={:?} tcp={:?} g={:.2} cube={:?}",
                    o.step,
                    a.iter()
                        .map(|x| (x * 100.0).round() / 100.0)
                        .collect::<Vec<_>>(),
                    &ob[14..17],
                    ob[17],
                    &ob[18..21]
                );
            }
            if o.terminated || o.truncated {
                if o.success {
                    succ += 1;
                } else {
                    println!("ep {ep} fail at {} viol {:?}", o.step, o.violation);
                }
                break;
            }
        }
    }
    println!("success {succ}/{n}");
}
