/*
 * bellows bridge firmware, as an Arduino sketch.
 *
 * This folder is both the firmware's source and a sketch: the Arduino IDE and
 * arduino-cli compile every .c file here, and main.c defines main(), so the
 * Arduino core's own main(), setup() and loop() (and its Timer0 interrupt)
 * are not linked in. The sketch is therefore the same program that
 * `make -C firmware` builds. Board: Arduino Uno or Nano (ATmega328P, 16 MHz).
 *
 * Wiring, flashing and pointing bellowsd at the board: docs/hardware.md.
 */
