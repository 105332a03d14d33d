//! The two CAN FD buses: FDCAN1 and FDCAN2, their bit timing, and the frames between seam's
//! `CanFrame` and embassy's `FdFrame`.
//!
//! Each bus runs embassy-stm32's buffered FD driver: its interrupt handler (FDCANx_IT0)
//! moves every received frame from the controller's Rx FIFO into a bounded channel and
//! feeds the Tx queue from another one, so the servo loop only ever touches the channels
//! (`try_write`, `try_receive`: never waits) and no frame waits for a task to be scheduled
//! behind the servo loop. The hardware keeps 3 frames per Rx FIFO; the channels hold
//! [`RX_QUEUE`] and [`TX_QUEUE`] per bus, several servo periods of the OpenArm's traffic.

use embassy_stm32::can::config::{DataBitTiming, FrameTransmissionConfig, NominalBitTiming};
use embassy_stm32::can::frame::{FdFrame, Header};
use embassy_stm32::can::{
    BufferedCanFd, BufferedFdCanReceiver, BufferedFdCanSender, CanConfigurator, OperatingMode,
    RxFdBuf, TxFdBuf,
};
use embassy_stm32::pac;
use seam_board_common::bit_timing::{BitTiming, Limits};
use seam_controller::config::BusConfig;
use seam_hal::embedded_can::Frame;
use seam_hal::CanFrame;
use static_cell::StaticCell;

/// The FDCAN kernel clock: PLL1Q (see `clocks.rs`). 80 MHz divides 1 and 5 Mbit/s exactly
/// into 80 and 16 time quanta.
pub const KERNEL_HZ: u32 = 80_000_000;
/// Sample point of the nominal (arbitration) phase, ‰ (CiA 601-3 recommends 80 %).
const NOMINAL_SAMPLE: u32 = 800;
/// Sample point of the data phase, ‰.
const DATA_SAMPLE: u32 = 750;
/// Frames queued from the bus for the servo loop, per bus.
pub const RX_QUEUE: usize = 32;
/// Frames queued from the servo loop for the bus, per bus.
pub const TX_QUEUE: usize = 32;

/// A bus whose bit rates this kernel clock cannot make exactly.
#[derive(Clone, Copy, Debug, defmt::Format)]
pub struct NoTiming {
    /// The bit rate asked for.
    pub bitrate: u32,
}

/// One bus's two ends, for the servo loop.
pub struct Bus {
    /// Frames to send.
    pub tx: BufferedFdCanSender,
    /// Frames received (or bus errors).
    pub rx: BufferedFdCanReceiver,
    /// The driver, kept for the whole run (its handles count references to it).
    _driver: BufferedCanFd<'static, TX_QUEUE, RX_QUEUE>,
}

/// The nominal and (for CAN FD) data timings of `bus`.
fn timings(bus: &BusConfig) -> Result<(BitTiming, Option<BitTiming>), NoTiming> {
    let nominal = BitTiming::exact(
        KERNEL_HZ,
        bus.bitrate,
        NOMINAL_SAMPLE,
        &Limits::FDCAN_NOMINAL,
    )
    .ok_or(NoTiming {
        bitrate: bus.bitrate,
    })?;
    let data = if bus.is_fd() {
        Some(
            BitTiming::exact(
                KERNEL_HZ,
                bus.data_bitrate,
                DATA_SAMPLE,
                &Limits::FDCAN_DATA,
            )
            .ok_or(NoTiming {
                bitrate: bus.data_bitrate,
            })?,
        )
    } else {
        None
    };
    Ok((nominal, data))
}

fn nz8(x: u16) -> core::num::NonZeroU8 {
    core::num::NonZeroU8::new(u8::try_from(x).unwrap_or(u8::MAX))
        .unwrap_or(core::num::NonZeroU8::MIN)
}

fn nz16(x: u16) -> core::num::NonZeroU16 {
    core::num::NonZeroU16::new(x).unwrap_or(core::num::NonZeroU16::MIN)
}

/// Which controller a bus index drives: bus 0 is FDCAN1, bus 1 FDCAN2.
pub fn regs(bus: u8) -> Option<pac::can::Fdcan> {
    match bus {
        0 => Some(pac::FDCAN1),
        1 => Some(pac::FDCAN2),
        _ => None,
    }
}

/// Configures `can` for `bus` (bit timings, CAN FD with bit-rate switch on an FD bus),
/// starts it in normal operation and returns its queues. `index` is the bus index (0 or 1).
pub fn start<const I: usize>(
    mut can: CanConfigurator<'static>,
    bus: &BusConfig,
    index: u8,
) -> Result<Bus, NoTiming> {
    let (nominal, data) = timings(bus)?;
    let mut config = can.config().set_nominal_bit_timing(NominalBitTiming {
        prescaler: nz16(nominal.prescaler),
        seg1: nz8(nominal.seg1),
        seg2: nz8(nominal.seg2),
        sync_jump_width: nz8(nominal.sjw),
    });
    if let Some(d) = data {
        config = config
            .set_data_bit_timing(DataBitTiming {
                transceiver_delay_compensation: true,
                prescaler: nz16(d.prescaler),
                seg1: nz8(d.seg1),
                seg2: nz8(d.seg2),
                sync_jump_width: nz8(d.sjw),
            })
            .set_frame_transmit(FrameTransmissionConfig::AllowFdCanAndBRS);
    }
    can.set_config(config.set_automatic_bus_off_recovery(true));
    let can = can.start(OperatingMode::NormalOperationMode);
    if let (Some(d), Some(r)) = (data, regs(index)) {
        enable_delay_compensation(r, &d);
    }
    defmt::info!(
        "can{=u8}: {=u32} bit/s (prescaler {=u16}, {=u32} tq, sample {=u32} per mille){}",
        index,
        nominal.bitrate(KERNEL_HZ),
        nominal.prescaler,
        nominal.quanta(),
        nominal.sample_permille(),
        if data.is_some() { ", CAN FD" } else { "" }
    );
    if let Some(d) = data {
        defmt::info!(
            "can{=u8}: data {=u32} bit/s (prescaler {=u16}, {=u32} tq, sample {=u32} per mille), bit-rate switch, delay compensation",
            index,
            d.bitrate(KERNEL_HZ),
            d.prescaler,
            d.quanta(),
            d.sample_permille()
        );
    }
    let buffered = buffer::<I>(can);
    Ok(Bus {
        tx: buffered.writer(),
        rx: buffered.reader(),
        _driver: buffered,
    })
}

/// The queues of bus `I` (one pair of statics per bus index).
fn buffer<const I: usize>(
    can: embassy_stm32::can::Can<'static>,
) -> BufferedCanFd<'static, TX_QUEUE, RX_QUEUE> {
    static TX: [StaticCell<TxFdBuf<TX_QUEUE>>; 2] = [StaticCell::new(), StaticCell::new()];
    static RX: [StaticCell<RxFdBuf<RX_QUEUE>>; 2] = [StaticCell::new(), StaticCell::new()];
    let tx = TX[I].init(TxFdBuf::new());
    let rx = RX[I].init(RxFdBuf::new());
    can.buffered_fd(tx, rx)
}

/// Switches the transmitter delay compensation on (DBTP.TDC, TDCR.TDCO), which the data
/// phase at 5 Mbit/s needs: the transceiver's loop delay (~100–200 ns) is most of a 200 ns
/// bit, so the controller checks its own bits at a secondary sample point, the measured
/// delay plus TDCO. embassy-stm32 rewrites DBTP without the TDC bit, so it is set here,
/// after the start, in configuration mode (INIT and CCE) as the reference manual requires.
/// TDCO = data prescaler × DTSEG1, as ST's HAL examples take it; no filter window (TDCF 0).
fn enable_delay_compensation(r: pac::can::Fdcan, d: &BitTiming) {
    r.cccr().modify(|w| w.set_init(true));
    while !r.cccr().read().init() {}
    r.cccr().modify(|w| w.set_cce(true));
    let offset = u8::try_from(d.prescaler * d.seg1).unwrap_or(0x7F).min(0x7F);
    r.tdcr().write(|w| {
        w.set_tdco(offset);
        w.set_tdcf(0);
    });
    r.dbtp().modify(|w| w.set_tdc(true));
    r.cccr().modify(|w| w.set_cce(false));
    r.cccr().modify(|w| w.set_init(false));
    while r.cccr().read().init() {}
}

/// `f` for the controller: an FD frame (with its bit-rate switch) as an FD frame, a classic
/// one as classic, a remote frame as remote.
pub fn to_hw(f: &CanFrame) -> Option<FdFrame> {
    let id = f.id();
    if f.is_remote_frame() {
        return FdFrame::new(Header::new(id, u8::try_from(f.dlc()).ok()?, true), &[0; 8]).ok();
    }
    let len = u8::try_from(f.data().len()).ok()?;
    let header = if f.is_fd() {
        Header::new_fd(id, len, false, f.bit_rate_switch())
    } else {
        Header::new(id, len, false)
    };
    FdFrame::new(header, f.data()).ok()
}

/// A frame from the controller as seam's `CanFrame`.
pub fn from_hw(f: &FdFrame) -> Option<CanFrame> {
    let h = f.header();
    if h.rtr() {
        return CanFrame::new_remote(*h.id(), usize::from(h.len()));
    }
    let data = f.data().get(..usize::from(h.len()))?;
    if h.fdcan() {
        CanFrame::new_fd(*h.id(), data, h.bit_rate_switching())
    } else {
        CanFrame::new(*h.id(), data)
    }
}
