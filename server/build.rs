//! Rebuild when a migration changes: `sqlx::migrate!` embeds them at compile
//! time, and without this line a new migration is silently left out.

fn main() {
    println!("cargo:rerun-if-changed=../migrations");
}
