//! The learner process: `gains-learner --run DIR` (started by the supervisor).
fn main() {
    // SAFETY: first thing in main, before any thread exists.
    unsafe { agents::prepare_process() };
    shm_schema::process::main(shm_schema::Role::Learner, learner::run::<shm_schema::Ipc>)
}
