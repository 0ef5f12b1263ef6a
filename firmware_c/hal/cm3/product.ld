/* Product image: a 72 MHz Cortex-M3 with 64 KiB flash (the top 3 KiB keep the signing key
 * and clock) and 20 KiB RAM (paper 3.2 class).
 * The link fails if code + constants exceed flash, or data + bss + stack exceed RAM. */
ENTRY(Reset_Handler)
MEMORY
{
    FLASH (rx)  : ORIGIN = 0x00000000, LENGTH = 61K
    KEYSTORE (r): ORIGIN = 0x0000F400, LENGTH = 3K   /* app/keystore.h: key page, two log pages */
    RAM   (rwx) : ORIGIN = 0x20000000, LENGTH = 20K
}
_stack_size = 4K;
_estack = ORIGIN(RAM) + LENGTH(RAM);
_keystore = ORIGIN(KEYSTORE);

SECTIONS
{
    .isr_vector : { KEEP(*(.isr_vector)) } > FLASH
    .text : { *(.text*) *(.rodata*) . = ALIGN(4); } > FLASH
    .ARM.exidx : { *(.ARM.exidx*) } > FLASH
    _sidata = LOADADDR(.data);
    .data : { _sdata = .; *(.data*) . = ALIGN(4); _edata = .; } > RAM AT > FLASH
    .bss (NOLOAD) : { _sbss = .; *(.bss*) *(COMMON) . = ALIGN(4); _ebss = .; } > RAM
    .stack (NOLOAD) : { . = ALIGN(8); . = . + _stack_size; } > RAM
    end = _ebss;
}
ASSERT(_ebss + _stack_size <= _estack, "RAM overflow: data + bss + stack exceed 20 KiB")
