/* QEMU mps2-an500 (MPS2 FPGA image AN500, Cortex-M7), as QEMU models it:
 *   0x00000000  4 MiB  ZBT SSRAM1 (boot memory: vector table, code, read-only data, weights)
 *   0x20000000  4 MiB  ZBT SSRAM2/3 (data, bss, arena, stack)
 *   0x60000000 16 MiB  PSRAM (unused here)
 * Both SSRAMs are RAM in QEMU; SSRAM1 plays the role of flash. */
MEMORY
{
  FLASH : ORIGIN = 0x00000000, LENGTH = 4M
  RAM   : ORIGIN = 0x20000000, LENGTH = 4M
}
