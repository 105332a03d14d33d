//! The controller side of the upstream link: datagrams in, chunks to the scheduler; requests,
//! time-sync replies, status and rejects out.
