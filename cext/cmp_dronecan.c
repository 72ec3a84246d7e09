/* The DroneCAN decoder and the telemetry decoder in C: see cmp_can.h. (To be written.) */
#include "cmp_can.h"
