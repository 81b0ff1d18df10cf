# bellows bridge firmware (ATmega328P, 16 MHz) and its simavr harness.
#
#   make                     build/bridge.elf and build/bridge.hex, then avr-size
#   make flash PORT=/dev/ttyACM0 [PROGRAMMER=arduino BAUD=115200]
#   make harness             build/harness, the simavr in-the-loop runner (GPL-3)
#   make sketch              compile bridge/ as an Arduino sketch (arduino-builder)
#
# Needs Debian's gcc-avr, avr-libc (and avrdude to flash); the harness needs
# simavr and libsimavr-dev; the sketch check arduino-builder and
# arduino-core-avr.

MCU        ?= atmega328p
F_CPU      ?= 16000000UL
BUILD      ?= build
PORT       ?=
# The Uno's and Nano's (new bootloader) Optiboot speak the arduino protocol at 115200.
PROGRAMMER ?= arduino
BAUD       ?= 115200

CC      = avr-gcc
OBJCOPY = avr-objcopy
SIZE    = avr-size

SRC  = $(wildcard bridge/*.c)
OBJ  = $(SRC:bridge/%.c=$(BUILD)/%.o)
DEPS = $(OBJ:.o=.d)

CFLAGS  = -std=c11 -mmcu=$(MCU) -DF_CPU=$(F_CPU) -Os -g \
          -Wall -Wextra -Wshadow -Wstrict-prototypes -Wconversion -Werror \
          -ffunction-sections -fdata-sections -MMD -MP $(EXTRA_CFLAGS)
LDFLAGS = -mmcu=$(MCU) -Wl,--gc-sections

.PHONY: all flash harness sketch clean size

all: $(BUILD)/bridge.elf $(BUILD)/bridge.hex size

$(BUILD):
	mkdir -p $@

$(BUILD)/%.o: bridge/%.c | $(BUILD)
	$(CC) $(CFLAGS) -c $< -o $@

$(BUILD)/bridge.elf: $(OBJ)
	$(CC) $(LDFLAGS) $^ -o $@

$(BUILD)/bridge.hex: $(BUILD)/bridge.elf
	$(OBJCOPY) -O ihex -R .eeprom $< $@

size: $(BUILD)/bridge.elf
	$(SIZE) --format=avr --mcu=$(MCU) $< 2>/dev/null || $(SIZE) $<

# Said before anything is built.
ifneq ($(filter flash,$(MAKECMDGOALS)),)
ifeq ($(PORT),)
$(error make flash needs PORT=/dev/ttyACM0 (or /dev/ttyUSB0, the board's serial port))
endif
endif

# The board must run Optiboot: an old-bootloader Nano (ATmegaBOOT) boot-loops
# after a watchdog reset until it is power-cycled (docs/hardware.md).
flash: $(BUILD)/bridge.hex
	@echo "flashing over the board's bootloader, which must be Optiboot (an old-bootloader Nano boot-loops after a watchdog reset: docs/hardware.md)"
	avrdude -p $(MCU) -c $(PROGRAMMER) -P $(PORT) -b $(BAUD) -D -U flash:w:$<:i

# The harness links libsimavr (GPL-3): see sim/LICENSE-NOTE. Nothing else does.
# (Debian's simavr.pc names libelf, whose -dev package the harness does not need.)
HARNESS_CFLAGS = -std=gnu11 -O2 -g -Wall -Wextra -Werror -I/usr/include/simavr
HARNESS_LIBS   = -lsimavr -lm

harness: $(BUILD)/harness

$(BUILD)/harness: sim/harness.c | $(BUILD)
	cc $(HARNESS_CFLAGS) $< -o $@ $(HARNESS_LIBS)

# Compiles the sketch folder with Debian's arduino-builder, as the IDE would.
ARDUINO_DIR ?= /usr/share/arduino
sketch: | $(BUILD)
	mkdir -p $(BUILD)/sketch $(BUILD)/sketch-cache
	arduino-builder -compile -hardware $(ARDUINO_DIR)/hardware -hardware /usr/share/arduino-builder \
	  -tools /usr/bin -fqbn arduino:avr:uno -build-path $(abspath $(BUILD)/sketch) \
	  -build-cache $(abspath $(BUILD)/sketch-cache) -warnings all \
	  -prefs "compiler.cpp.extra_flags=-DDECIMAL_DIG=17" bridge/bridge.ino

clean:
	rm -rf $(BUILD)

-include $(DEPS)
