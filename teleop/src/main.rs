//! The teleop process: `gains-teleop --run DIR` (started by the supervisor).
fn main() {
    shm_schema::process::main(shm_schema::Role::Teleop, teleop::run::<shm_schema::Ipc>)
}
