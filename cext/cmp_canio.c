/* CAN transports in C, SocketCAN and socketcand: see cmp_can.h. (To be written.) */
#include "cmp_can.h"
