/* STM32H743ZI (RM0433, "Memory map"): where each part of the firmware goes.
 *
 *   FLASH    0x0800_0000  2 MiB   code and constants (both banks, contiguous)
 *   RAM      0x2000_0000  128 KiB DTCM: .data and .bss (queues, executors, the log
 *                                 buffer), heap pool 4 (.uninit)
 *   AXISRAM  0x2400_0000  512 KiB the stack at the bottom (STACK below), heap pool 1 above
 *   SRAM123  0x3000_0000  288 KiB SRAM1..3: the Node (about 141 KB), heap pool 2
 *   SRAM4    0x3800_0000   64 KiB heap pool 3
 *
 * The stack needs far more than DTCM holds, at start-up only: building the Node takes
 * about 310 KB of stack (`main`'s frame, 17 KB, and `memory::write_node`'s, 280 KB:
 * `Node::new` inlined there builds the 115 KB Controller, the 23 KB Uplink and
 * its 141 KB result on the stack before the result moves to its place), so the stack has
 * STACK bytes at the bottom of AXI SRAM. It grows down towards 0x2400_0000, below which
 * nothing is mapped: an overflow faults (into the HardFault handler, which puts the drives
 * in their safe state) instead of running over data.
 *
 * The heap (the jerk limiters' planners, about 400 KB for the OpenArm) is four pools, the
 * rest of AXI SRAM, of SRAM1..3, SRAM4 and DTCM: no region holds it beside the Node and
 * the stack. The pools and the Node are never loaded nor zeroed (NOLOAD); the firmware writes
 * them at start-up, SRAM1..3 after switching its clocks on (crate::memory). ITCM and the
 * backup SRAM are not used. */
MEMORY
{
  FLASH   : ORIGIN = 0x08000000, LENGTH = 2M
  RAM     : ORIGIN = 0x20000000, LENGTH = 128K
  AXISRAM : ORIGIN = 0x24000000, LENGTH = 512K
  SRAM123 : ORIGIN = 0x30000000, LENGTH = 288K
  SRAM4   : ORIGIN = 0x38000000, LENGTH = 64K
}

STACK = 336K; /* crate::memory::STACK */

/* The stack (cortex-m-rt's link.x takes these instead of the end of RAM). */
_stack_end = ORIGIN(AXISRAM);
_stack_start = ORIGIN(AXISRAM) + STACK;

SECTIONS
{
  .axisram ORIGIN(AXISRAM) + STACK (NOLOAD) : ALIGN(8)
  {
    *(.axisram .axisram.*);
    . = ALIGN(8);
  } > AXISRAM

  .sram123 (NOLOAD) : ALIGN(8)
  {
    *(.sram123 .sram123.*);
    . = ALIGN(8);
  } > SRAM123

  .sram4 (NOLOAD) : ALIGN(8)
  {
    *(.sram4 .sram4.*);
    . = ALIGN(8);
  } > SRAM4
} INSERT AFTER .uninit;
