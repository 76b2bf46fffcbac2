//! The simhost process: `gains-simhost --run DIR` (started by the supervisor).
fn main() {
    shm_schema::process::main(
        shm_schema::Role::Simhost,
        simhost::process::run::<shm_schema::Ipc>,
    )
}
