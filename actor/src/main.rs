//! The actor process: `gains-actor --run DIR` (started by the supervisor).
fn main() {
    shm_schema::process::main(
        shm_schema::Role::Actor,
        actor::run::<iceoryx2::prelude::ipc::Service>,
    )
}
