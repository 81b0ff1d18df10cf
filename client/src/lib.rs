//! bellows client
