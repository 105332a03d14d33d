//! The seam servo node on an STM32H743 (NUCLEO-H743ZI2), driving the OpenArm: two CAN FD
//! buses of eight Damiao motors each, the policy over a COBS-framed UART.
//!
//! ```text
//!  policy host ═ USART3 (COBS) ═ link::reader/writer ═ channels ═╗
//!                                                Node::servo + Node::serve_link, every 4 ms,
//!  e-stop (PF12) ───────────────────────────────────────────── on the interrupt executor (servo.rs)
//!  FDCAN1 (PD0/PD1) ═ ISR ═ queues ═╝   FDCAN2 (PB5/PB6) ═ ISR ═ queues ═╝
//! ```
//!
//! Start-up, in order: clocks and peripherals; SRAM1..3 and the heap; caches and the cycle counter; the
//! safe-state frames for the panic handler; the two FDCANs; the UART; the RNG; the node
//! (its only allocations); the heap sealed; the servo loop on the interrupt executor and the
//! link and logging tasks on the thread executor. See README.md for pins, clocks and what
//! is measured.

#![no_std]
#![no_main]

mod can;
mod clocks;
mod io;
mod link;
mod memory;
mod panic;
mod servo;

use defmt_rtt as _;
use embassy_executor::{Executor, InterruptExecutor};
use embassy_stm32::gpio::{Input, Pull};
use embassy_stm32::interrupt::{InterruptExt, Priority};
use embassy_stm32::rng::Rng;
use embassy_stm32::usart::{self, BufferedUart};
use embassy_stm32::{bind_interrupts, interrupt, peripherals, rng};
use seam_board_common::heap::Counting;
use seam_board_common::openarm::openarm;
use seam_board_common::safe_state::SafeFrames;
use seam_controller::{Method, Node};
use seam_link_protocol::Key;
use static_cell::{ConstStaticCell, StaticCell};

mod key {
    include!(concat!(env!("OUT_DIR"), "/link_key.rs"));
}

/// The robot (a static: it is 14 KB, not to be copied around main's frame).
static CONFIG: seam_controller::RobotConfig = openarm();

/// The method the node executes.
const METHOD: Method = Method::AsyncBlend;

/// The heap, for `Node::new`'s allocations only.
#[global_allocator]
pub static HEAP: Counting = Counting::new();

bind_interrupts!(struct Irqs {
    FDCAN1_IT0 => embassy_stm32::can::IT0InterruptHandler<peripherals::FDCAN1>;
    FDCAN1_IT1 => embassy_stm32::can::IT1InterruptHandler<peripherals::FDCAN1>;
    FDCAN2_IT0 => embassy_stm32::can::IT0InterruptHandler<peripherals::FDCAN2>;
    FDCAN2_IT1 => embassy_stm32::can::IT1InterruptHandler<peripherals::FDCAN2>;
    USART3 => usart::BufferedInterruptHandler<peripherals::USART3>;
    RNG => rng::InterruptHandler<peripherals::RNG>;
});

/// The servo loop's executor, run from the UART4 interrupt (UART4 itself is unused).
static SERVO: InterruptExecutor = InterruptExecutor::new();

#[interrupt]
unsafe fn UART4() {
    // SAFETY: the executor's interrupt, called from it alone, after `SERVO.start`.
    unsafe { SERVO.on_interrupt() }
}

/// Stops here with a log line; the panic handler puts the drives in their safe state.
fn fail(what: &str) -> ! {
    defmt::error!("start-up failed: {=str}", what);
    panic!("start-up failed")
}

#[cortex_m_rt::entry]
fn main() -> ! {
    let p = embassy_stm32::init(clocks::config());
    memory::enable_sram123();
    let heap_bytes = memory::init_heap(&HEAP);
    let Some(mut core) = cortex_m::Peripherals::take() else {
        fail("core peripherals taken twice");
    };
    core.SCB.enable_icache();
    core.SCB.enable_dcache(&mut core.CPUID);
    core.DCB.enable_trace();
    cortex_m::peripheral::DWT::unlock();
    core.DWT.enable_cycle_counter();
    defmt::info!(
        "seam on STM32H743 at {=u32} MHz; {=str}",
        clocks::CPU_HZ / 1_000_000,
        METHOD.as_str()
    );
    if key::DEVELOPMENT_KEY {
        defmt::warn!("link key: the development key (32 zero bytes); build with SEAM_LINK_KEY_FILE for a robot");
    }

    let config = &CONFIG;
    if config.validate().is_err() || config.buses().len() != 2 {
        fail("the robot configuration needs two buses and must validate");
    }
    let safe = SafeFrames::of(config);
    defmt::info!(
        "panic handler armed: {=usize} safe-state frames ({=u8} drives without one)",
        safe.frames().len(),
        safe.missing
    );
    panic::arm(safe);

    let buses = config.buses();
    let (Some(bus0), Some(bus1)) = (buses.first(), buses.get(1)) else {
        fail("two buses");
    };
    let can1 = embassy_stm32::can::CanConfigurator::new(p.FDCAN1, p.PD0, p.PD1, Irqs);
    let can2 = embassy_stm32::can::CanConfigurator::new(p.FDCAN2, p.PB5, p.PB6, Irqs);
    let (Ok(can1), Ok(can2)) = (
        can::start::<0>(can1, bus0, 0),
        can::start::<1>(can2, bus1, 1),
    ) else {
        fail("a bus's bit rate does not divide the FDCAN kernel clock");
    };
    panic::bus_up(0);
    panic::bus_up(1);

    // Const cells: the buffers are never built on the stack.
    static UART_TX: ConstStaticCell<[u8; 4096]> = ConstStaticCell::new([0; 4096]);
    static UART_RX: ConstStaticCell<[u8; 4096]> = ConstStaticCell::new([0; 4096]);
    let mut uart_config = usart::Config::default();
    uart_config.baudrate = link::BAUD;
    let Ok(uart) = BufferedUart::new(
        p.USART3,
        p.PD9,
        p.PD8,
        UART_TX.take(),
        UART_RX.take(),
        Irqs,
        uart_config,
    ) else {
        fail("USART3");
    };
    let (uart_tx, uart_rx) = uart.split();

    let estop = Input::new(p.PF12, Pull::Up);
    let reset = Input::new(p.PC13, Pull::Down);
    let mut rng = Rng::new(p.RNG, Irqs);

    let now = seam_hal::Instant::from_micros(embassy_time::Instant::now().as_micros());
    let before = HEAP.allocations();
    let node = match memory::build_node(config, METHOD, Key::new(key::LINK_KEY), now, &mut rng) {
        Ok(n) => n,
        Err(e) => {
            defmt::error!("node: {}", defmt::Display2Format(&e));
            fail("the node refused the configuration")
        }
    };
    HEAP.seal();
    let h = HEAP.stats();
    defmt::info!(
        "node: {=usize} B in SRAM1..3; heap: {=usize} allocations, {=usize} of {=usize} B held (peak {=usize}), largest block {=usize} B, {=usize} failed",
        core::mem::size_of::<Node>(),
        h.allocations - before,
        h.used,
        heap_bytes,
        h.peak,
        h.largest,
        h.failed
    );
    if h.failed > 0 {
        fail("the heap is too small");
    }

    let io = io::BoardIo::new([can1, can2], estop);
    let period_us = u32::try_from(config.servo_period_us()).unwrap_or(4000);
    interrupt::UART4.set_priority(Priority::P1);
    let servo = SERVO.start(interrupt::UART4);
    match servo::run(node, io, reset, period_us) {
        Ok(t) => servo.spawn(t),
        Err(_) => fail("servo task"),
    }

    static THREAD: StaticCell<Executor> = StaticCell::new();
    THREAD.init(Executor::new()).run(|spawner| {
        match (
            link::reader(uart_rx),
            link::writer(uart_tx),
            servo::report(),
        ) {
            (Ok(r), Ok(w), Ok(l)) => {
                spawner.spawn(r);
                spawner.spawn(w);
                spawner.spawn(l);
            }
            _ => fail("link tasks"),
        }
    })
}
