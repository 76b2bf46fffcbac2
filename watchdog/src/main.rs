//! `gains-watchdog --run DIR`: the watchdog role as its own process.

fn main() {
    shm_schema::process::main(shm_schema::Role::Watchdog, watchdog::run::<shm_schema::Ipc>)
}
