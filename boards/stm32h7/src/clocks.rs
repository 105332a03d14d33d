//! The clock tree.
//!
//! ```text
//! HSE 8 MHz (bypass: the ST-LINK's MCO on a NUCLEO-H743ZI2)
//!   └ /2 = 4 MHz ─ PLL1 ×240 = VCO 960 MHz (wide range)
//!        ├ P /2  = 480 MHz  SYSCLK → CPU 480 MHz, AHB /2 240 MHz, APB1..4 /2 120 MHz
//!        └ Q /12 =  80 MHz  FDCAN kernel clock: 1 Mbit/s = 80 tq, 5 Mbit/s = 16 tq
//! HSI48 → RNG kernel clock;  PCLK1 120 MHz → USART3;  TIM2 (240 MHz) → embassy-time
//! ```
//!
//! 480 MHz needs voltage scale 0 (VOS0), which only revision V silicon has (every
//! STM32H743 sold since 2019, the NUCLEO-H743ZI2's included); the flash wait states follow
//! from it (embassy-stm32 sets them).

use embassy_stm32::rcc::{
    mux, AHBPrescaler, APBPrescaler, Hse, HseMode, Pll, PllDiv, PllMul, PllPreDiv, PllSource,
    Sysclk, VoltageScale,
};
use embassy_stm32::time::Hertz;

/// CPU clock, Hz: what the DWT cycle counter counts.
pub const CPU_HZ: u32 = 480_000_000;

/// The configuration for `embassy_stm32::init`.
pub fn config() -> embassy_stm32::Config {
    let mut c = embassy_stm32::Config::default();
    let rcc = &mut c.rcc;
    rcc.hse = Some(Hse {
        freq: Hertz(8_000_000),
        mode: HseMode::Bypass,
    });
    rcc.hsi48 = Some(Default::default());
    rcc.pll1 = Some(Pll {
        source: PllSource::HSE,
        prediv: PllPreDiv::DIV2,
        mul: PllMul::MUL240,
        fracn: None,
        divp: Some(PllDiv::DIV2),
        divq: Some(PllDiv::DIV12),
        divr: None,
    });
    rcc.sys = Sysclk::PLL1_P;
    rcc.d1c_pre = AHBPrescaler::DIV1;
    rcc.ahb_pre = AHBPrescaler::DIV2;
    rcc.apb1_pre = APBPrescaler::DIV2;
    rcc.apb2_pre = APBPrescaler::DIV2;
    rcc.apb3_pre = APBPrescaler::DIV2;
    rcc.apb4_pre = APBPrescaler::DIV2;
    rcc.voltage_scale = VoltageScale::Scale0;
    rcc.mux.fdcansel = mux::Fdcansel::PLL1_Q;
    c
}
