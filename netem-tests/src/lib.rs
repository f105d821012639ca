//! netem-tests: the latency and fault-injection harness.
//!
//! Not built yet (issue #6): impairment backends, scenarios, reports.
