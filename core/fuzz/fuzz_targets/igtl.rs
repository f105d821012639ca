//! What an OpenIGTLink client sends the site's or the console's server (`core::igtl::Incoming`),
//! cut into pieces as TCP may deliver them: an error closes that client, memory stays within one
//! header and one bounded body.
#![no_main]

use gateway_core::igtl::Incoming;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Some((&cut, rest)) = data.split_first() else {
        return;
    };
    let mut incoming = Incoming::default();
    for piece in rest.chunks(usize::from(cut).max(1)) {
        if incoming.push(piece).is_err() {
            break;
        }
    }
});
