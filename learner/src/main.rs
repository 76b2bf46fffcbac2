//! The learner process: `gains-learner --run DIR` (started by the supervisor).
fn main() {
    shm_schema::process::main(
        shm_schema::Role::Learner,
        learner::run::<iceoryx2::prelude::ipc::Service>,
    )
}
