/*
 * Stack high-water mark: the free RAM between the end of .noinit and the stack
 * is painted with a pattern at start-up, and whatever the stack has reached
 * no longer holds it. stack_unused() counts the untouched bytes on the
 * board; the simavr harness reads the same pattern from the simulated RAM.
 */
#ifndef BRIDGE_STACK_H
#define BRIDGE_STACK_H

#include <stdint.h>

#define STACK_PAINT 0xC5

void stack_paint(void);
uint16_t stack_unused(void);

#endif
