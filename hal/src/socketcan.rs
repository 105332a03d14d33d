//! The CAN bus over Linux SocketCAN (the `socketcan` crate).

use crate::can::{BusError, CanFrame};
use embedded_can::Frame;
use socketcan::{CanSocket, EmbeddedFrame, Socket};
use std::io;

/// A non-blocking raw CAN socket on one interface (`can0`, `vcan0`, ...).
#[derive(Debug)]
pub struct SocketCanBus {
    socket: CanSocket,
    /// Frames received that seam cannot represent (CAN FD, error frames), discarded.
    pub discarded: u64,
}

impl SocketCanBus {
    /// Opens `iface` in non-blocking mode.
    pub fn open(iface: &str) -> io::Result<Self> {
        let socket = CanSocket::open(iface)?;
        socket.set_nonblocking(true)?;
        Ok(SocketCanBus {
            socket,
            discarded: 0,
        })
    }

    /// The underlying socket, for settings this adapter does not wrap (filters, timeouts).
    #[must_use]
    pub fn socket(&self) -> &CanSocket {
        &self.socket
    }
}

fn to_socketcan(frame: &CanFrame) -> Option<socketcan::CanFrame> {
    if frame.is_remote_frame() {
        socketcan::CanFrame::new_remote(frame.id(), frame.dlc())
    } else {
        socketcan::CanFrame::new(frame.id(), frame.data())
    }
}

fn from_socketcan(frame: &socketcan::CanFrame) -> Option<CanFrame> {
    match frame {
        socketcan::CanFrame::Data(_) => {
            CanFrame::new(EmbeddedFrame::id(frame), EmbeddedFrame::data(frame))
        }
        socketcan::CanFrame::Remote(_) => {
            CanFrame::new_remote(EmbeddedFrame::id(frame), EmbeddedFrame::dlc(frame))
        }
        socketcan::CanFrame::Error(_) => None,
    }
}

fn map_io(e: &io::Error) -> nb::Error<BusError> {
    match e.kind() {
        io::ErrorKind::WouldBlock => nb::Error::WouldBlock,
        _ if e.raw_os_error() == Some(105) => nb::Error::WouldBlock, // ENOBUFS: tx queue full
        _ if e.raw_os_error() == Some(100) => nb::Error::Other(BusError::BusOff), // ENETDOWN
        _ => nb::Error::Other(BusError::Io),
    }
}

impl embedded_can::nb::Can for SocketCanBus {
    type Frame = CanFrame;
    type Error = BusError;

    fn transmit(&mut self, frame: &CanFrame) -> nb::Result<Option<CanFrame>, BusError> {
        let f = to_socketcan(frame).ok_or(nb::Error::Other(BusError::Io))?;
        self.socket.write_frame(&f).map_err(|e| map_io(&e))?;
        Ok(None)
    }

    fn receive(&mut self) -> nb::Result<CanFrame, BusError> {
        loop {
            let f = self.socket.read_frame().map_err(|e| map_io(&e))?;
            match from_socketcan(&f) {
                Some(frame) => return Ok(frame),
                None => self.discarded += 1,
            }
        }
    }
}
