//! The actor process: `gains-actor --run DIR` (started by the supervisor).
fn main() {
    // SAFETY: first thing in main, before any thread exists.
    unsafe { agents::prepare_process() };
    shm_schema::process::main(shm_schema::Role::Actor, actor::run::<shm_schema::Ipc>)
}
