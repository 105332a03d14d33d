# The motion run inside the vcan test VM, sourced by /init (busybox sh) with the settings
# run.sh wrote to /motion.env:
#   MOTION_MODULES   the 9p and virtio modules, in the insmod order modorder.py computed
#   MOTION_IFACES    one vcan per configured bus, in configuration order
#   MOTION_CAN       the same as a --can argument (socketcan:vcan0,vcan1,...)
#   MOTION_OUT       host directory shared read-write (tag "out"): logs and summaries
#   MOTION_SEAM      the seam binary (host path)
#   MOTION_PY        the Python interpreter with numpy and seam_client (host path)
#   MOTION_POLICY    tests/vcan/policy.py (host path)
#   MOTION_CONFIG    the robot configuration TOML (host path)
#   MOTION_CONFIG_JSON  its `seam config show --json` (host path)
#   MOTION_KEY       the link key file (host path)
#   MOTION_PORT MOTION_METHOD MOTION_SECONDS MOTION_READY_TIMEOUT
#   CANOPEN_CONFIG CANOPEN_CONFIG_JSON  the CANopen scenario's robot (tests/vcan/canopen.toml)
#   CANOPEN_DRIVE    tests/vcan/canopen_drive.py (run by MOTION_PY, which has python-canopen)
#   CANOPEN_IFACE CANOPEN_PORT CANOPEN_BUS_ARG
#   MIT_CONFIG MIT_CONFIG_JSON  the MIT run's robot (a copy of tests/vcan/openarm-arm.toml in MOTION_OUT) and its JSON
#   MIT_IFACE        its bus, a CAN FD vcan (mtu 72) of the bus's name
#   MIT_PORT         its policy client's UDP port
# The host's root is mounted read-only at /host (tag "hostroot") and every program below
# runs in `chroot /host`, so the host's paths, interpreter and libraries work unchanged.

# Seconds since boot, for the phase timings.
up() { cut -d' ' -f1 /proc/uptime; }

# The policy client (tests/vcan/policy.py) of one run, its files in MOTION_OUT named after
# the run's NAME (NAME.ready, NAME.stop, NAME.json, NAME.log):
# policy_start H NAME PORT CONFIG_JSON DURATION CONNECT_TIMEOUT starts it in the background
# (H: the environment command of the chroot); POLICY_PID = its pid.
policy_start() {
	local H="$1" O="$MOTION_OUT"
	rm -f "/host$O/$2.ready" "/host$O/$2.stop"
	chroot /host $H "$MOTION_PY" "$MOTION_POLICY" --addr "127.0.0.1:$3" --key "$MOTION_KEY" \
		--config "$4" --duration "$5" \
		--ready "$O/$2.ready" --stop-file "$O/$2.stop" --connect-timeout "$6" \
		--out "$O/$2.json" >"/host$O/$2.log" 2>&1 &
	POLICY_PID=$!
}
# policy_ready TAG NAME PID: waits up to MOTION_READY_TIMEOUT s (0.5 s polls) for NAME.ready,
# while the client lives; on a timeout kills it. TAG names the run in the messages.
policy_ready() {
	local n=0
	while [ ! -f "/host$MOTION_OUT/$2.ready" ]; do
		if ! kill -0 $3 2>/dev/null; then
			echo "VCAN $1: the policy client exited before it was ready"
			return 1
		fi
		n=$((n + 1))
		if [ $n -gt $((MOTION_READY_TIMEOUT * 2)) ]; then
			echo "VCAN $1: the policy client was not ready within ${MOTION_READY_TIMEOUT} s"
			kill $3
			return 1
		fi
		sleep 0.5
	done
}
# policy_stop NAME PID: NAME.stop, up to 10 s for the client to exit, then SIGTERM; returns
# its exit status.
policy_stop() {
	local n=0
	touch "/host$MOTION_OUT/$1.stop"
	while kill -0 $2 2>/dev/null && [ $n -lt 40 ]; do
		sleep 0.25
		n=$((n + 1))
	done
	kill $2 2>/dev/null
	wait $2
}

motion() {
	. /motion.env
	local m t0 ok=0
	t0=$(up)
	echo "VCAN MOTION: start at ${t0} s"
	echo "VCAN MOTION: insmod $MOTION_MODULES"
	for m in $MOTION_MODULES; do
		# Already loaded (also needed by the CAN tests): /sys/module names use '_' for '-'.
		[ -d "/sys/module/$(echo "$m" | tr - _)" ] && continue
		insmod /lib/modules/$m.ko || { echo "VCAN MOTION: insmod $m failed"; return 1; }
	done
	mkdir -p /host
	mount -t 9p -o trans=virtio,version=9p2000.L,ro,msize=512000,cache=loose hostroot /host ||
		{ echo "VCAN MOTION: mounting the host's root over 9p failed"; return 1; }
	# A writable scratch directory inside the read-only host root: /tmp, unless the checkout
	# lives there (a tmpfs over /tmp would hide it), then /var/tmp.
	local scratch=/tmp
	case "$MOTION_OUT" in /tmp/*) scratch=/var/tmp ;; esac
	mount -t proc proc /host/proc && mount -t sysfs sysfs /host/sys &&
		mount -t devtmpfs devtmpfs /host/dev && mount -t tmpfs tmpfs "/host$scratch" ||
		{ echo "VCAN MOTION: mounts inside /host failed"; return 1; }
	mount -t 9p -o trans=virtio,version=9p2000.L,rw,msize=512000 out "/host$MOTION_OUT" ||
		{ echo "VCAN MOTION: mounting the output share failed"; return 1; }
	for i in $MOTION_IFACES; do
		if ! ip link show "$i" >/dev/null 2>&1; then
			ip link add dev "$i" type vcan || { echo "VCAN MOTION: ip link add $i failed"; return 1; }
		fi
		ip link set "$i" up || { echo "VCAN MOTION: ip link set $i up failed"; return 1; }
	done

	local H="/usr/bin/env -i PATH=/usr/local/bin:/usr/bin:/bin HOME=$scratch TMPDIR=$scratch RUST_LOG=info OPENBLAS_NUM_THREADS=1"
	local O="$MOTION_OUT"

	# The client first: importing numpy takes a while on an emulated CPU.
	policy_start "$H" policy "$MOTION_PORT" "$MOTION_CONFIG_JSON" $((MOTION_SECONDS + 120)) $((MOTION_READY_TIMEOUT + 60))
	local policy_pid=$POLICY_PID
	policy_ready MOTION policy $policy_pid || return 1
	echo "VCAN MOTION: policy client ready at $(up) s ($(cat "/host$O/policy.ready"))"

	candump -L $MOTION_IFACES >/log/motion.log 2>/log/motion-candump.err &
	local candump_pid=$!
	renice -n -10 -p $candump_pid >/dev/null
	sleep 0.5
	kill -0 $candump_pid 2>/dev/null || { echo "VCAN MOTION: candump did not start: $(cat /log/motion-candump.err)"; return 1; }

	chroot /host $H "$MOTION_SEAM" drives --config "$MOTION_CONFIG" --can "$MOTION_CAN" \
		--duration $((MOTION_SECONDS + 120)) --json >"/host$O/drives.json" 2>"/host$O/drives.log" &
	local drives_pid=$!
	sleep 1
	kill -0 $drives_pid 2>/dev/null || { echo "VCAN MOTION: seam drives exited at once: $(tail -n 5 "/host$O/drives.log")"; return 1; }
	echo "VCAN MOTION: seam drives up at $(up) s; seam run --method $MOTION_METHOD --duration $MOTION_SECONDS"

	timeout $((MOTION_SECONDS + 120)) chroot /host $H "$MOTION_SEAM" run --config "$MOTION_CONFIG" \
		--method "$MOTION_METHOD" --can "$MOTION_CAN" --upstream "udp:127.0.0.1:$MOTION_PORT" \
		--key "$MOTION_KEY" --duration "$MOTION_SECONDS" --json >"/host$O/run.json" 2>"/host$O/run.log"
	local run_rc=$?
	echo "VCAN MOTION: seam run exited with $run_rc at $(up) s"

	policy_stop policy $policy_pid
	local policy_rc=$?
	sleep 0.5
	kill $candump_pid
	wait $candump_pid
	cp /log/motion.log "/host$O/motion-candump.log" || { echo "VCAN MOTION: copying the candump log failed"; return 1; }

	# The CAN e-stop (--estop can:0:0x0F0:600), with the drives still up and no policy: a
	# safety relay sends 0x0F0 with byte 0 = 0x00 (released) as fast as cansend goes (every
	# 0.1-0.2 s under emulation) for 4 s of uptime; then it reports pressed (0x01), or falls
	# silent. Either is the e-stop, some 4 s into the run.
	local first="${MOTION_IFACES%% *}" estop_case relay_pid
	for estop_case in press silent; do
		(
			until_s=$(awk '{print $1 + 4}' /proc/uptime)
			while [ "$(awk -v e="$until_s" '{print ($1 < e)}' /proc/uptime)" = 1 ]; do
				cansend "$first" 0F0#00
				sleep 0.05
			done
			if [ "$estop_case" = press ]; then
				while :; do cansend "$first" 0F0#01; sleep 0.05; done
			fi
		) &
		relay_pid=$!
		timeout 90 chroot /host $H "$MOTION_SEAM" run --config "$MOTION_CONFIG" --method "$MOTION_METHOD" \
			--can "$MOTION_CAN" --upstream "udp:127.0.0.1:$((MOTION_PORT + 1))" --key "$MOTION_KEY" \
			--duration 8 --estop can:0:0x0F0:600 --json \
			>"/host$O/estop-$estop_case.json" 2>"/host$O/estop-$estop_case.log"
		echo "VCAN MOTION: e-stop run ($estop_case) exited with $? at $(up) s"
		kill $relay_pid 2>/dev/null
		wait $relay_pid 2>/dev/null
	done

	kill -TERM $drives_pid 2>/dev/null
	wait $drives_pid
	local drives_rc=$?
	echo "VCAN MOTION: policy exited with $policy_rc, seam drives with $drives_rc," \
		"candump logged $(wc -l </log/motion.log) frames; done at $(up) s ($(echo "$(up) $t0" | awk '{printf "%.1f", $1 - $2}') s)"
	sync
	# The MIT run's and the CANopen scenario's outcomes are judged on the host
	# (mit_check.py, canopen_check.py, from their statuses and summaries), so that a failure
	# there still leaves every check to run.
	local mit_rc=0
	mit_motion "$H" || mit_rc=$?
	echo "VCAN MIT: finished with status $mit_rc at $(up) s"
	sync
	local co_rc=0
	canopen_motion "$scratch" "$H" || co_rc=$?
	echo "VCAN CANOPEN: finished with status $co_rc at $(up) s"
	sync
	[ $run_rc -eq 0 ] && [ $policy_rc -eq 0 ] && [ $drives_rc -eq 0 ] && [ -s /log/motion.log ] && ok=1
	[ $ok -eq 1 ]
}

# --- The MIT run ---------------------------------------------------------------------------
# One OpenArm arm (tests/vcan/openarm-arm.toml: eight Damiao motors in MIT mode) on a CAN FD
# vcan named after its bus (mtu 72, set before it comes up): candump, a policy client,
# `seam drives` (simulated MIT motors) and `seam run` for MOTION_SECONDS, as the CiA 402 run
# but with `--rt` (SCHED_FIFO, as on the robot): an MIT motor takes each command when it
# arrives, there is no SYNC to latch them, so the spacing of the frames on the wire is part
# of what is checked, and a daemon preempted in the middle of a cycle's frames by the
# programs sharing the emulated CPUs spreads them over more than a period. `seam drives`
# runs under SCHED_FIFO too, below the daemon (priority 10, as the CANopen drive): the
# motors are hardware of their own, and starved of the CPU for longer than the reply
# timeout they count as lost.
# The exit statuses go to mit-status.txt, the summaries and logs to MOTION_OUT as mit-*;
# tools/can_limits.py and tests/vcan/mit_check.py judge them on the host.
mit_motion() {
	local H="$1" O="$MOTION_OUT" I="$MIT_IFACE"
	local policy_rc=255 drives_rc=255 run_rc=255 candump_pid policy_pid drives_pid
	echo "VCAN MIT: start at $(up) s, iface $I, config $(basename "$MIT_CONFIG")"
	rm -f "/host$O/mit-status.txt"
	ip link add dev "$I" type vcan && ip link set dev "$I" mtu 72 && ip link set "$I" up ||
		{ echo "VCAN MIT: creating $I (vcan, mtu 72) failed"; return 1; }
	[ "$(cat "/sys/class/net/$I/mtu")" = 72 ] ||
		{ echo "VCAN MIT: $I has mtu $(cat "/sys/class/net/$I/mtu"), not 72 (CAN FD)"; return 1; }
	ip link show "$I"

	policy_start "$H" mit-policy "$MIT_PORT" "$MIT_CONFIG_JSON" $((MOTION_SECONDS + 120)) $((MOTION_READY_TIMEOUT + 60))
	policy_pid=$POLICY_PID
	policy_ready MIT mit-policy $policy_pid || return 1
	echo "VCAN MIT: policy client ready at $(up) s"

	candump -L "$I" >/log/mit.log 2>/log/mit-candump.err &
	candump_pid=$!
	renice -n -10 -p $candump_pid >/dev/null
	sleep 0.5
	kill -0 $candump_pid 2>/dev/null || { echo "VCAN MIT: candump did not start: $(cat /log/mit-candump.err)"; return 1; }

	chroot /host $H chrt -f 10 "$MOTION_SEAM" drives --config "$MIT_CONFIG" --can "socketcan:$I" \
		--duration $((MOTION_SECONDS + 120)) --json >"/host$O/mit-drives.json" 2>"/host$O/mit-drives.log" &
	drives_pid=$!
	sleep 1
	if kill -0 $drives_pid 2>/dev/null; then
		echo "VCAN MIT: seam drives up at $(up) s; seam run --method $MOTION_METHOD --duration $MOTION_SECONDS"
		timeout $((MOTION_SECONDS + 120)) chroot /host $H "$MOTION_SEAM" run --config "$MIT_CONFIG" \
			--method "$MOTION_METHOD" --can "socketcan:$I" --upstream "udp:127.0.0.1:$MIT_PORT" \
			--key "$MOTION_KEY" --duration "$MOTION_SECONDS" --rt --json >"/host$O/mit-run.json" 2>"/host$O/mit-run.log"
		run_rc=$?
		echo "VCAN MIT: seam run exited with $run_rc at $(up) s"
	else
		echo "VCAN MIT: seam drives exited at once: $(tail -n 5 "/host$O/mit-drives.log")"
	fi

	policy_stop mit-policy $policy_pid
	policy_rc=$?
	kill -TERM $drives_pid 2>/dev/null
	wait $drives_pid
	drives_rc=$?
	sleep 0.5
	kill $candump_pid
	wait $candump_pid
	cp /log/mit.log "/host$O/mit-candump.log" || { echo "VCAN MIT: copying the candump log failed"; return 1; }
	echo "run=$run_rc drives=$drives_rc policy=$policy_rc" >"/host$O/mit-status.txt"
	echo "VCAN MIT: policy exited with $policy_rc, seam drives with $drives_rc," \
		"candump logged $(wc -l </log/mit.log) frames; done at $(up) s"
	[ $run_rc -eq 0 ] && [ $drives_rc -eq 0 ] && [ $policy_rc -eq 0 ]
}

# --- The CANopen scenario -----------------------------------------------------------------
# seam's master against an independent CiA 402 drive (tests/vcan/canopen_drive.py, on
# python-canopen: its SDO server, NMT, heartbeat, EMCY) on its own vcan, robot
# tests/vcan/canopen.toml (2 joints, nodes 1 and 2):
#   1. the drive process (both nodes) and candump; `seam run` commissions the drives (SDO),
#      starts them, walks them to operation enabled and moves them with the policy client's
#      chunks; once both drives have been enabled for CO_CYCLES cycles,
#   2. the fault file appears: node 2 sends EMCY 0x2310 and latches fault, the daemon stops
#      the robot; the file is removed and the daemon gets SIGUSR1 (fault reset): the master
#      sends the controlword's fault reset edge and walks the drive to operation enabled
#      again, and the motion goes on for CO_CYCLES more cycles of node 2; then SIGTERM
#      (a requested stop, the drives switched off);
#   3. node 1 without an 0x6502 object (--no-modes-object: its SDO server aborts the read)
#      and node 2 without CSP in 0x6502 (--no-csp, a second process): a short `seam run`
#      whose commissioning of both must be refused, naming each drive, 0x6502, and node
#      1's abort code.
# The events with their uptimes go to canopen-events.txt; every file lands in MOTION_OUT as
# canopen-*. tests/vcan/canopen_check.py judges them on the host. The drives run under
# SCHED_FIFO (--realtime): each stands for hardware of its own, and on an emulated CPU
# shared with the daemon, the client and candump a Python process otherwise answers an
# SDO later than the master's retry time.
CO_CYCLES=400

# Shell builtins only from here on (no awk, cut or $(...) in the polling loops): every fork
# costs an emulated CPU time the Python drive needs.
# CO_VAL = the value of KEY in the drive's status line of node NODE: co_get NODE KEY.
co_get() {
	CO_VAL=
	local line
	[ -f "$CO_STATUS" ] || return 1
	while read -r line; do
		case "$line" in
		"node=$1 "*)
			case "$line" in *" $2="*) ;; *) return 1 ;; esac
			CO_VAL=${line#* $2=}
			CO_VAL=${CO_VAL%% *}
			return 0
			;;
		esac
	done <"$CO_STATUS"
	return 1
}
co_status() { co_get "$1" "$2" && echo "$CO_VAL"; }
co_ge() { co_get "$1" "$2" && [ -n "$CO_VAL" ] && [ "$CO_VAL" -ge "$3" ]; }
co_is() { co_get "$1" "$2" && [ "$CO_VAL" = "$3" ]; }
# CO_NOW = whole seconds since boot.
co_now() {
	read -r CO_NOW _ </proc/uptime
	CO_NOW=${CO_NOW%.*}
}
# co_until SECONDS WHAT COMMAND...: polls COMMAND every 0.25 s (uptime deadline) while the
# drive (and the daemon, while it runs) live.
co_until() {
	local what=$2 end
	co_now
	end=$((CO_NOW + $1))
	shift 2
	while ! "$@"; do
		co_now
		if [ "$CO_NOW" -ge "$end" ]; then
			co_event "timeout" "waiting for $what"
			return 1
		fi
		if ! kill -0 $CO_DRIVE_PID 2>/dev/null; then
			co_event "error" "the drive exited while waiting for $what"
			return 1
		fi
		if [ -n "$CO_SEAM_PID" ] && ! kill -0 $CO_SEAM_PID 2>/dev/null; then
			co_event "error" "seam run exited while waiting for $what"
			return 1
		fi
		sleep 0.25
	done
}
# co_stop PID NAME: SIGTERM, up to 15 s to exit, then its threads' stacks (SIGUSR2, to its
# log) and SIGKILL; returns its exit status.
co_stop() {
	local pid=$1 n=0
	kill -TERM $pid 2>/dev/null
	while kill -0 $pid 2>/dev/null && [ $n -lt 75 ]; do
		sleep 0.2
		n=$((n + 1))
	done
	if kill -0 $pid 2>/dev/null; then
		co_event error "$2 did not exit within 15 s of SIGTERM: stacks to its log, SIGKILL"
		kill -USR2 $pid 2>/dev/null
		sleep 1
		kill -KILL $pid 2>/dev/null
	fi
	wait $pid
}
co_event() {
	local u
	read -r u _ </proc/uptime
	echo "$u $*" >>"$CO_EVENTS"
	echo "VCAN CANOPEN: $* at $u s"
}

canopen_motion() {
	local scratch="$1" H="$2" O="$MOTION_OUT" I="$CANOPEN_IFACE" rc=0
	CO_EVENTS="/host$O/canopen-events.txt"
	CO_STATUS="/host$scratch/canopen-status.txt"
	CO_SEAM_PID=
	: >"$CO_EVENTS"
	co_event start "iface $I, config $(basename "$CANOPEN_CONFIG")"
	ip link add dev "$I" type vcan && ip link set "$I" up || { co_event error "ip link add $I failed"; return 1; }
	rm -f "/host$scratch/canopen.fault" "$CO_STATUS"

	candump -L "$I" >/log/canopen.log 2>/log/canopen-candump.err &
	local candump_pid=$!
	renice -n -10 -p $candump_pid >/dev/null
	# The client and the drive import (numpy, python-canopen) side by side.
	policy_start "$H" canopen-policy "$CANOPEN_PORT" "$CANOPEN_CONFIG_JSON" 600 $((MOTION_READY_TIMEOUT + 120))
	CO_POLICY_PID=$POLICY_PID
	chroot /host $H "$MOTION_PY" "$CANOPEN_DRIVE" --channel "$I" --node 1,2 \
		--fault-file "$scratch/canopen.fault" --fault-node 2 --status "$scratch/canopen-status.txt" \
		--realtime 10 --out "$O/canopen-drive.json" 2>"/host$O/canopen-drive.log" &
	CO_DRIVE_PID=$!
	co_until 60 "the drive's first status" test -s "$CO_STATUS" || rc=1
	[ $rc -eq 0 ] && co_event drive-up "$(tr '\n' ';' <"$CO_STATUS")"
	local n=0
	while [ $rc -eq 0 ] && [ ! -f "/host$O/canopen-policy.ready" ]; do
		kill -0 $CO_POLICY_PID 2>/dev/null || { co_event error "the policy client exited before it was ready"; rc=1; }
		n=$((n + 1))
		[ $n -gt $((MOTION_READY_TIMEOUT * 5)) ] && { co_event error "the policy client was not ready"; rc=1; }
		sleep 0.2
	done

	local seam_rc=255
	if [ $rc -eq 0 ]; then
		chroot /host $H "$MOTION_SEAM" run --config "$CANOPEN_CONFIG" --method "$MOTION_METHOD" \
			--can "socketcan:$I" --upstream "udp:127.0.0.1:$CANOPEN_PORT" --key "$MOTION_KEY" \
			--duration 300 --json >"/host$O/canopen-run.json" 2>"/host$O/canopen-run.log" &
		CO_SEAM_PID=$!
		# chroot and env exec: the job's pid is seam's, the one SIGUSR1 and SIGTERM go to.
		sleep 0.2
		co_event seam-run "pid $CO_SEAM_PID"
		if co_until 60 "both drives enabled for $CO_CYCLES cycles" co_ge 1 enabled $CO_CYCLES &&
			co_until 10 "node 2 enabled for $CO_CYCLES cycles" co_ge 2 enabled $CO_CYCLES; then
			co_event enabled "$(tr '\n' ';' <"$CO_STATUS")"
			touch "/host$scratch/canopen.fault"
			co_event fault-file-created
			co_until 10 "node 2 in fault" co_is 2 state fault && co_event drive-fault "$(co_status 2 sw)" || rc=1
			sleep 2
			rm -f "/host$scratch/canopen.fault"
			co_event fault-file-removed
			sleep 0.5
			kill -USR1 $CO_SEAM_PID && co_event sigusr1 "fault reset asked for (pid $CO_SEAM_PID, $(cat /proc/$CO_SEAM_PID/comm 2>/dev/null))"
			co_until 15 "node 2's fault reset" co_ge 2 resets 1 && co_event drive-reset "$(co_status 2 state)" || rc=1
			co_until 60 "node 2 enabled for $CO_CYCLES cycles after the reset" co_ge 2 after_reset $CO_CYCLES &&
				co_event moving-again "$(tr '\n' ';' <"$CO_STATUS")" || rc=1
		else
			rc=1
		fi
		kill -TERM $CO_SEAM_PID 2>/dev/null && co_event sigterm "stop requested"
		n=0
		while kill -0 $CO_SEAM_PID 2>/dev/null && [ $n -lt 150 ]; do
			sleep 0.2
			n=$((n + 1))
		done
		kill -KILL $CO_SEAM_PID 2>/dev/null && co_event error "seam run killed after 30 s"
		wait $CO_SEAM_PID
		seam_rc=$?
		co_event seam-exit "status $seam_rc"
		CO_SEAM_PID=
	fi
	policy_stop canopen-policy $CO_POLICY_PID
	local policy_rc=$?
	co_stop $CO_DRIVE_PID "the drive"
	local drive_rc=$?
	co_event drive-exit "status $drive_rc, policy $policy_rc"
	sleep 0.3
	kill $candump_pid
	wait $candump_pid
	cp /log/canopen.log "/host$O/canopen-candump.log" || rc=1

	# A drive without CSP (node 2): commissioning must be refused.
	rm -f "$CO_STATUS" "/host$scratch/canopen-status2.txt"
	candump -L "$I" >/log/canopen-nocsp.log 2>/log/canopen-candump.err &
	candump_pid=$!
	renice -n -10 -p $candump_pid >/dev/null
	chroot /host $H "$MOTION_PY" "$CANOPEN_DRIVE" --channel "$I" --node 1 --no-modes-object \
		--status "$scratch/canopen-status.txt" \
		--realtime 10 --out "$O/canopen-nocsp-drive1.json" 2>"/host$O/canopen-nocsp-drive1.log" &
	local drive1_pid=$!
	chroot /host $H "$MOTION_PY" "$CANOPEN_DRIVE" --channel "$I" --node 2 --no-csp \
		--status "$scratch/canopen-status2.txt" \
		--realtime 10 --out "$O/canopen-nocsp-drive2.json" 2>"/host$O/canopen-nocsp-drive2.log" &
	local drive2_pid=$!
	CO_DRIVE_PID=$drive2_pid
	co_until 60 "the drive without CSP's first status" test -s "/host$scratch/canopen-status2.txt" || rc=1
	CO_DRIVE_PID=$drive1_pid
	co_until 60 "the CSP drive's first status" test -s "$CO_STATUS" || rc=1
	co_event nocsp-drives-up
	timeout 90 chroot /host $H "$MOTION_SEAM" run --config "$CANOPEN_CONFIG" --method "$MOTION_METHOD" \
		--can "socketcan:$I" --upstream "udp:127.0.0.1:$((CANOPEN_PORT + 1))" --key "$MOTION_KEY" \
		--duration 6 --json >"/host$O/canopen-nocsp-run.json" 2>"/host$O/canopen-nocsp-run.log"
	local nocsp_rc=$?
	echo "$nocsp_rc" >"/host$O/canopen-nocsp-run.status"
	co_event nocsp-seam-exit "status $nocsp_rc"
	co_stop $drive1_pid "the CSP drive (node 1)"
	local d1_rc=$?
	co_stop $drive2_pid "the drive without CSP (node 2)"
	local d2_rc=$?
	co_event nocsp-drives-exit "status $d1_rc $d2_rc"
	sleep 0.3
	kill $candump_pid
	wait $candump_pid
	cp /log/canopen-nocsp.log "/host$O/canopen-nocsp-candump.log" || rc=1
	co_event done "$(wc -l </log/canopen.log) + $(wc -l </log/canopen-nocsp.log) frames logged"
	[ $rc -eq 0 ] && [ $drive_rc -eq 0 ] && [ $d1_rc -eq 0 ] && [ $d2_rc -eq 0 ] && [ $policy_rc -eq 0 ] && [ $seam_rc -eq 0 ]
}
