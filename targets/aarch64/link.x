/* QEMU virt: RAM from 0x4000_0000 (size set by -m; the image needs < 64 MiB for crn-r18).
 * The stack sits at the bottom of RAM so that an overflow leaves RAM instead of corrupting
 * .bss (the arena); it is NOLOAD, so QEMU may place the DTB there before boot (unused). */
ENTRY(_start)

MEMORY
{
    RAM (rwx) : ORIGIN = 0x40000000, LENGTH = 1024M
}

STACK_SIZE = 1M;

SECTIONS
{
    .stack (NOLOAD) : ALIGN(16)
    {
        __stack_bottom = .;
        . += STACK_SIZE;
        __stack_top = .;
    } > RAM

    .text : ALIGN(4096)
    {
        KEEP(*(.text.entry))
        *(.text .text.*)
    } > RAM

    .rodata : ALIGN(64)
    {
        *(.rodata .rodata.*)
    } > RAM

    .data : ALIGN(64)
    {
        *(.data .data.*)
    } > RAM

    .bss (NOLOAD) : ALIGN(64)
    {
        __bss_start = .;
        *(.bss .bss.*)
        *(COMMON)
        . = ALIGN(8);
        __bss_end = .;
    } > RAM

    /DISCARD/ :
    {
        *(.eh_frame .eh_frame_hdr)
        *(.comment)
    }
}
