//! certs: the CA and per-role certificates for the gateways.
//!
//! Not built yet (issue #4): certificate creation with rcgen, roles carried in the certificate.
