-- KEYS: the six job keys. ARGV: id, token, idle_ms. Back to the queue without counting the attempt.
if not holds(ARGV[2]) then return 0 end
transition(ARGV[1], 'queued')
local attempts = tonumber(redis.call('HGET', JOB, 'attempts'))
if attempts > 0 then redis.call('HSET', JOB, 'attempts', attempts - 1) end
redis.call('HSET', JOB, 'progress_step', 0)
redis.call('HDEL', JOB, 'lease_token')
local s = redis.call('HMGET', JOB, 'entry_id', 'worker_id')
redis.call('XCLAIM', STREAM, 'workers', s[2], 0, s[1], 'IDLE', ARGV[3], 'JUSTID')
return 1
