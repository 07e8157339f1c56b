// `sqlx::migrate!` embeds the migrations directory at compile time; without
// this, a migration added later is not embedded until something else in the
// crate changes.
fn main() {
    println!("cargo:rerun-if-changed=migrations");
}
